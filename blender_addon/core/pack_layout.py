"""The template pack's names and version rule (docs/template-pack.md); plain Python, no bpy and no imports.

The runtime defines the same in cnos_runtime/pack.py; tests/runtime/test_pack_contract.py checks they agree.
"""

FORMAT, VERSION = "cnos-template-pack", 2
MANIFEST = "pack.json"
RGB_DIR, MASK_DIR, MASK_VISIB_DIR, DEPTH_DIR = "rgb", "mask", "mask_visib", "depth"
MODEL_TO_SOURCE = "model_to_source"
"""An object entry's {"R": 9 numbers row-major, "t": 3 numbers mm}: X_source = R X_model + t, from the pack
model's frame to the frame of the file the user onboarded (absent: the identity)."""


def object_folder(obj_id: int) -> str:
    return f"templates/{obj_id:06d}"


def model_file(obj_id: int) -> str:
    return f"models/obj_{obj_id:06d}.ply"


def texture_file(obj_id: int) -> str:
    return f"models/obj_{obj_id:06d}.png"


def view_file(kind: str, view_id: int, suffix: str = ".png") -> str:
    return f"{kind}/{view_id:06d}{suffix}"


def mask_file(kind: str, view_id: int) -> str:
    """BOP's instance mask name IMID_GTID.png (a template view has the one instance 0)."""
    return f"{kind}/{view_id:06d}_000000.png"


def major_version(version) -> int | None:
    """The major version of a manifest's `version`: an integer N, or a string "N" or "N.M..."; None otherwise."""
    if isinstance(version, bool):
        return None
    if isinstance(version, int):
        return version
    parts = version.split(".") if isinstance(version, str) else []
    if parts and all(part.isascii() and part.isdigit() for part in parts):
        return int(parts[0])
    return None


def version_supported(version) -> bool:
    """True for a version this add-on can read (and extend): the major version it writes."""
    return major_version(version) == VERSION
