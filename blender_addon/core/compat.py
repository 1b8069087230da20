"""Everything that differs between Blender 4.2 LTS and 5.x, in one place (branch on bpy.app.version)."""

import bpy

BLENDER_5 = bpy.app.version >= (5, 0, 0)

DEPTH_PASS = "Depth"
OBJECT_INDEX_PASS = "Object Index" if BLENDER_5 else "IndexOB"
"""Names of the passes as they appear in multilayer EXR channel names ("ViewLayer.<pass>.<channel>")."""


def set_multilayer_exr_output(image_settings) -> None:
    """Make renders write a 32-bit uncompressed multilayer EXR (5.0 needs media_type set first)."""
    if BLENDER_5:
        image_settings.media_type = "MULTI_LAYER_IMAGE"
    image_settings.file_format = "OPEN_EXR_MULTILAYER"
    image_settings.color_depth = "32"
    image_settings.exr_codec = "NONE"


def use_shader_nodes(idblock) -> None:
    """Give a material or world its node tree (always there in 5.x, where use_nodes is deprecated)."""
    if not BLENDER_5:
        idblock.use_nodes = True


def pass_channel(channels: dict, view_layer: str, pass_name: str, channel: str):
    """One channel of a multilayer EXR as read by exr.read_exr, e.g. ("ViewLayer", "Depth", "Z")."""
    return channels.get(f"{view_layer}.{pass_name}.{channel}")


def enable_gpu() -> str | None:
    """Enable every GPU device Cycles finds; returns the backend name, or None when there is none."""
    addon = bpy.context.preferences.addons.get("cycles")
    if addon is None:
        return None
    prefs = addon.preferences
    for backend in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL"):
        try:
            prefs.compute_device_type = backend
        except TypeError:
            continue
        prefs.refresh_devices()
        gpus = [device for device in prefs.devices if device.type == backend]
        if gpus:
            for device in prefs.devices:
                device.use = device.type == backend
            return backend
    prefs.compute_device_type = "NONE"
    return None
