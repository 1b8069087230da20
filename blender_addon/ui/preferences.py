"""Add-on preferences: the defaults that new scenes' CNOS settings start from."""

import bpy

from .properties import SHARED_FIELDS, apply_preferences, shared_annotations

ADDON_ID = __package__.rpartition(".")[0]
"""The add-on's module name: "blender_addon" as a package, "bl_ext.<repo>.opencnos" as an extension."""


class CNOS_AP_preferences(bpy.types.AddonPreferences):
    """Defaults for the CNOS panel (views, samples, resolution, lighting, device, output folder)."""

    bl_idname = ADDON_ID
    __annotations__ = shared_annotations()

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        for name in SHARED_FIELDS:
            layout.prop(self, name)


def addon_preferences(context=None):
    """This add-on's preferences, or None when it was registered without being enabled as an add-on."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def apply_to_new_scenes() -> None:
    """Give every scene that has not had them yet the preferences' defaults."""
    preferences = addon_preferences()
    if preferences is None:
        return
    for scene in bpy.data.scenes:
        if not scene.cnos.defaults_applied:
            apply_preferences(scene.cnos, preferences)


@bpy.app.handlers.persistent
def _on_load_post(*_args) -> None:
    apply_to_new_scenes()


def register() -> None:
    if _on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_on_load_post)
    # bpy.data is restricted while add-ons load at start-up; the current file gets the defaults just after.
    # Persistent: a file loaded before the timer fires must not free it (Blender 4.2 then crashes at exit).
    bpy.app.timers.register(apply_to_new_scenes, first_interval=0.0, persistent=True)


def unregister() -> None:
    if bpy.app.timers.is_registered(apply_to_new_scenes):
        bpy.app.timers.unregister(apply_to_new_scenes)
    if _on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_on_load_post)
