"""Write small synthetic template packs (numpy + PIL, no Blender) for runtime tests.

Each view of object k shows a filled rectangle of a known box in the object's colour over black; the mask is
that rectangle. Poses and intrinsics are known per view, so a reader's output can be checked exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from cnos_runtime import pack

COLOURS = [(220, 40, 40), (40, 200, 60), (50, 70, 230), (230, 200, 30)]


BOX_HALF_SIZES = (30.0, 20.0, 10.0)  # mm: every object's model is this box, centred on its origin
BOX_FACES = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
             (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]


def write_box_model(path: Path, half_sizes) -> None:
    """An ASCII PLY box mesh (8 corners, 12 triangles) centred on the origin."""
    corners = [(x, y, z) for x in (-half_sizes[0], half_sizes[0]) for y in (-half_sizes[1], half_sizes[1])
               for z in (-half_sizes[2], half_sizes[2])]
    lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y",
             "property float z", "element face 12", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{v:.1f}" for v in corner) for corner in corners]
    lines += [f"3 {a} {b} {c}" for a, b, c in BOX_FACES]
    Path(path).write_text("\n".join(lines) + "\n")


def view_box(obj_index: int, view_id: int, size: int) -> tuple[int, int, int, int]:
    """The rectangle (x0, y0, x1, y1), end exclusive, drawn in a view: it varies with object and view."""
    x0 = 4 + 3 * view_id + 2 * obj_index
    y0 = 6 + 2 * view_id
    return x0, y0, x0 + size // 2 + 5 * obj_index, y0 + size // 3 + 4 * view_id


def view_pose(obj_index: int, view_id: int) -> tuple[np.ndarray, np.ndarray]:
    angle = 0.3 * view_id + obj_index
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    t = np.array([10.0 * obj_index, -5.0 * view_id, 400.0 + view_id])
    return R, t


def view_K(size: int, view_id: int) -> np.ndarray:
    return np.array([[100.0 + view_id, 0.0, size / 2], [0.0, 100.0 + view_id, size / 2], [0.0, 0.0, 1.0]])


def write_pack(root: Path, obj_ids=(1, 2), views: int = 3, size: int = 64, version: int = pack.PACK_VERSION) -> Path:
    """Write a valid pack with `views` views per object at `root`, through the runtime's pack writer; version 1
    is the older layout (masks mask/VIEW.png), version 2 BOP's (mask/ and mask_visib/VIEW_000000.png)."""
    root = Path(root)
    with pack.pack_writer(root) as temp:
        objects, models_info = [], {}
        for obj_index, obj_id in enumerate(obj_ids):
            model = temp / pack.model_file(obj_id)
            model.parent.mkdir(exist_ok=True)
            write_box_model(model, BOX_HALF_SIZES)
            models_info[obj_id] = {"diameter": 100.0 + obj_id}
            folder = temp / pack.object_folder(obj_id)
            (folder / pack.RGB_DIR).mkdir(parents=True)
            (folder / pack.MASK_DIR).mkdir()
            (folder / pack.MASK_VISIB_DIR).mkdir()
            cameras, scene_gt = {}, {}
            for view_id in range(views):
                x0, y0, x1, y1 = view_box(obj_index, view_id, size)
                rgb = np.zeros((size, size, 3), np.uint8)
                rgb[y0:y1, x0:x1] = COLOURS[obj_index % len(COLOURS)]
                mask = np.zeros((size, size), np.uint8)
                mask[y0:y1, x0:x1] = 255
                Image.fromarray(rgb).save(folder / pack.view_file(pack.RGB_DIR, view_id))
                if version == 1:
                    Image.fromarray(mask).save(folder / pack.view_file(pack.MASK_DIR, view_id))
                else:
                    for kind in (pack.MASK_DIR, pack.MASK_VISIB_DIR):
                        Image.fromarray(mask).save(folder / pack.mask_file(kind, view_id))
                R, t = view_pose(obj_index, view_id)
                cameras[view_id] = {"cam_K": view_K(size, view_id).ravel(), "depth_scale": 1.0}
                scene_gt[view_id] = [{"obj_id": obj_id, "cam_R_m2c": R.ravel(), "cam_t_m2c": t}]
            pack.write_object_files(folder, cameras, scene_gt)
            objects.append({"obj_id": obj_id, "name": f"synthetic_{obj_id}", "model": pack.model_file(obj_id),
                            "source_sha256": pack.sha256_file(model), "diameter_mm": 100.0 + obj_id,
                            "views": views})
        pack.write_manifest(temp, {"created_by": {"tool": "tests", "version": "0"},
                                   "viewpoints": {"source": "synthetic", "count": views}, "objects": objects},
                            models_info)
    if version != pack.PACK_VERSION:
        edit_manifest(root, lambda manifest: manifest.update(version=version))
    return root


def edit_manifest(root: Path, edit) -> None:
    """Apply `edit(manifest_dict)` to pack.json in place."""
    path = Path(root) / "pack.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))

