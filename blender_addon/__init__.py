"""OpenCNOS Blender extension: turns CAD models into CNOS template packs.

Importable as a plain package (``blender_addon.core`` is the UI-free API used by the CLI and the
tests); Blender loads it as an extension (``bl_ext.<repo>.opencnos``) and calls ``register()``.
The UI modules are imported only on registration, so ``import blender_addon.core`` stays UI-free.
"""


def register() -> None:
    from . import ui

    ui.register()


def unregister() -> None:
    from . import ui

    ui.unregister()
