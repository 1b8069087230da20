"""The panel's settings (stored per scene) and the OnboardConfig they describe."""

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, PointerProperty, StringProperty

from ..core.config import DEVICES, LIGHTINGS, UNITS, VIEW_COUNTS, OnboardConfig

DEFAULTS = OnboardConfig()
"""The paper's and the benchmark's defaults, the single source of every default below."""

SHARED_FIELDS = ("views", "samples", "resolution", "lighting", "device", "output_dir")
"""Settings that the add-on preferences hold defaults for."""


def _enum_items(values) -> list[tuple[str, str, str]]:
    return [(str(value), str(value), "") for value in values]


def shared_annotations() -> dict:
    """Property definitions shared by the preferences and the scene settings (one definition each)."""
    return {
        "views": EnumProperty(
            name="Views", description="Viewpoints on the icosphere's vertices (42 is the CNOS default)",
            items=[(str(n), str(n), f"Icosphere with {s} subdivisions") for n, s in VIEW_COUNTS.items()],
            default=str(DEFAULTS.views)),
        "samples": IntProperty(name="Samples", description="Cycles samples per view", min=1, soft_max=1024,
                               default=DEFAULTS.samples),
        "resolution": IntProperty(name="Resolution", description="Template width and height in pixels",
                                  min=8, soft_max=1024, default=DEFAULTS.resolution, subtype="PIXEL"),
        "lighting": EnumProperty(name="Lighting", description="studio: soft key light with the camera, fill "
                                 "and ambient; random: seeded random lights", items=_enum_items(LIGHTINGS),
                                 default=DEFAULTS.lighting),
        "device": EnumProperty(name="Device", description="Cycles device (GPU falls back to CPU when absent)",
                               items=_enum_items(DEVICES), default=DEFAULTS.device),
        "output_dir": StringProperty(name="Output", description="Template pack folder (created or updated)",
                                     subtype="DIR_PATH", default="//cnos_pack"),
    }


class CNOS_PG_settings(bpy.types.PropertyGroup):
    """What to onboard and how: shown in the 3D View sidebar's CNOS tab."""

    __annotations__ = {
        "source": EnumProperty(name="Source", items=[
            ("SELECTED", "Selected", "The selected mesh objects"),
            ("FOLDER", "Folder", "Every model file in a folder")], default="SELECTED"),
        "models_dir": StringProperty(name="Models", description="Folder of PLY/OBJ/glTF/STL models",
                                     subtype="DIR_PATH"),
        "obj_ids": StringProperty(name="Object ids", description="BOP obj_id per model, e.g. \"1 2 5\" "
                                  "(empty: the next free ids)"),
        **shared_annotations(),
        "units": EnumProperty(name="Units", description="Model file units (auto decides by size)",
                              items=_enum_items(UNITS), default=DEFAULTS.units),
        "seed": IntProperty(name="Seed", description="Seed of the random lighting", min=0, default=DEFAULTS.seed),
        "depth": BoolProperty(name="Depth", description="Also write depth maps (EXR, mm)", default=DEFAULTS.depth),
        "depth_png": BoolProperty(name="PNG Depth", description="Also write 16-bit PNG depth (mm / 0.1, BOP "
                                  "style), readable by bop_toolkit as a split's depth", default=DEFAULTS.depth_png),
        "defaults_applied": BoolProperty(default=False, options={"HIDDEN"}),
    }


def onboard_config(settings) -> OnboardConfig:
    """The OnboardConfig the settings describe (raises ValueError on a bad combination)."""
    return OnboardConfig(views=int(settings.views), samples=settings.samples, resolution=settings.resolution,
                         units=settings.units, lighting=settings.lighting, seed=settings.seed,
                         device=settings.device, depth=settings.depth,
                         depth_png=settings.depth_png)


def parse_obj_ids(text: str) -> list[int] | None:
    """"1 2 5" or "1, 2, 5" -> [1, 2, 5]; empty -> None (the core checks one distinct id per model)."""
    try:
        return [int(field) for field in text.replace(",", " ").split()] or None
    except ValueError:
        raise ValueError(f"object ids must be integers, got {text!r}") from None


def apply_preferences(settings, preferences) -> None:
    """Copy the preferences' defaults into the scene settings."""
    for name in SHARED_FIELDS:
        setattr(settings, name, getattr(preferences, name))
    settings.defaults_applied = True


CLASSES = (CNOS_PG_settings,)


def register() -> None:
    bpy.types.Scene.cnos = PointerProperty(type=CNOS_PG_settings)


def unregister() -> None:
    del bpy.types.Scene.cnos
