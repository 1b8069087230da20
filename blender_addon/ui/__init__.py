"""The add-on's Blender UI: sidebar panel, operators and preferences over the UI-free core."""

import bpy

from . import operators, panel, preferences, properties

CLASSES = (*properties.CLASSES, preferences.CNOS_AP_preferences, *operators.CLASSES, *panel.CLASSES)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register()
    preferences.register()


def unregister() -> None:
    preferences.unregister()
    properties.unregister()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
