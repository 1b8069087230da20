"""BOP-format writers shared by template packs and rendered test scenes (JSON entries, models_info, PLY in mm)."""

import json
from pathlib import Path

import numpy as np

from .disk import write_atomic


def write_json_atomic(path, obj, bop_style: bool = True) -> Path:
    """Write JSON through a temporary sibling and a rename. With bop_style, a top-level dict gets one key per
    line as bop_toolkit writes it; otherwise the JSON is indented."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if bop_style and isinstance(obj, dict):
        lines = [f"  {json.dumps(str(key))}: {json.dumps(value, sort_keys=True)}" for key, value in obj.items()]
        text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    else:
        text = json.dumps(obj, indent=2) + "\n"
    return write_atomic(path, text.encode())


def _flat(matrix) -> list[float]:
    return [float(x) for x in np.asarray(matrix, dtype=np.float64).ravel()]


def scene_camera_entry(K, R_w2c=None, t_w2c=None, depth_scale: float = 1.0) -> dict:
    """One scene_camera.json entry: cam_K row-major, depth_scale, and the world-to-camera pose in mm if given."""
    entry = {"cam_K": _flat(K), "depth_scale": float(depth_scale)}
    if R_w2c is not None:
        entry["cam_R_w2c"] = _flat(R_w2c)
        entry["cam_t_w2c"] = _flat(t_w2c)
    return entry


def scene_gt_entry(obj_id: int, R_m2c, t_m2c) -> dict:
    """One object of a scene_gt.json entry: model-to-camera rotation (row-major) and translation in mm."""
    return {"obj_id": int(obj_id), "cam_R_m2c": _flat(R_m2c), "cam_t_m2c": _flat(t_m2c)}


def mask_bbox(mask, offset=(0, 0)) -> list[int]:
    """bop_toolkit's `calc_2d_bbox` of a boolean mask's pixels: [x_min, y_min, x_max - x_min, y_max - y_min]
    (so one pixel is [x, y, 0, 0]), shifted by -offset where the mask lies on a larger canvas;
    [-1, -1, -1, -1] when empty (as calc_gt_info)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min() - offset[0]), int(ys.min() - offset[1]), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def gt_info_entry(mask_visib, mask_all, valid=None, silhouette=None, offset=(0, 0)) -> dict:
    """One scene_gt_info.json entry as bop_toolkit's calc_gt_info computes it, from the visible mask, the
    unoccluded mask in the image and the valid-depth mask. `silhouette` is the unoccluded mask on a larger
    canvas whose pixel (offset) is the image's (0, 0): px_count_all, bbox_obj and so visib_fract then count
    the part of a truncated object outside the image. Without visible pixels both boxes are -1s."""
    mask_visib, mask_all = np.asarray(mask_visib, bool), np.asarray(mask_all, bool)
    valid = np.ones_like(mask_all) if valid is None else np.asarray(valid, bool)
    silhouette, offset = (mask_all, (0, 0)) if silhouette is None else (np.asarray(silhouette, bool), offset)
    px_all, px_visib = int(silhouette.sum()), int(mask_visib.sum())
    return {
        "bbox_obj": mask_bbox(silhouette, offset) if px_visib else [-1, -1, -1, -1],
        "bbox_visib": mask_bbox(mask_visib),
        "px_count_all": px_all,
        "px_count_valid": int((mask_all & valid).sum()),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all else 0.0,
    }


def coco_rle(mask) -> dict:
    """Uncompressed COCO RLE of a boolean mask as calc_gt_coco writes it: run lengths over the column-major
    pixels, starting with the run of zeros (0 if the first pixel is set), and size [H, W]."""
    flat = np.asarray(mask, bool).ravel(order="F")
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], changes, [flat.size]])).tolist()
    return {"counts": ([0] if flat.size and flat[0] else []) + counts, "size": list(np.shape(mask))}


def coco_bbox(mask) -> list[int]:
    """COCO's [x, y, w, h] of a non-empty mask (w, h count pixels, as bop_toolkit's bbox_from_binary_mask)."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


class SceneGtCoco:
    """One scene's scene_gt_coco.json as bop_toolkit's calc_gt_coco.py writes it with --use_all_gt: every
    image; per instance with a visible and an amodal pixel the visible mask as RLE, its area, the amodal
    box and `ignore` when less than `min_visib` is visible. Timestamps are left out (re-renders are
    byte-identical)."""

    def __init__(self, dataset_name: str, split: str, obj_ids, min_visib: float = 0.1):
        self.min_visib = min_visib
        self.content = {
            "info": {"description": f"{dataset_name}_{split}", "url": "https://github.com/thodan/bop_toolkit",
                     "version": "0.1.0", "contributor": ""},
            "licenses": [],
            "categories": [{"id": int(i), "name": str(i), "supercategory": dataset_name} for i in obj_ids],
            "images": [], "annotations": [],
        }

    def add_image(self, im_id: int, file_name: str, size: tuple[int, int], obj_ids, masks_visib, masks_all,
                  visib_fracts) -> None:
        """`file_name` relative to the scene folder, `size` (width, height)."""
        width, height = size
        self.content["images"].append({"id": int(im_id), "file_name": file_name, "width": int(width),
                                       "height": int(height), "license": 1, "coco_url": "", "flickr_url": ""})
        annotations = self.content["annotations"]
        for obj_id, visib, full, visib_fract in zip(obj_ids, masks_visib, masks_all, visib_fracts, strict=True):
            visib, full = np.asarray(visib, bool), np.asarray(full, bool)
            if not visib.any() or not full.any():  # calc_gt_coco skips these
                continue
            annotations.append({
                "id": len(annotations) + 1, "image_id": int(im_id), "category_id": int(obj_id), "iscrowd": 0,
                "area": int(visib.sum()), "bbox": coco_bbox(full), "segmentation": coco_rle(visib),
                "width": int(visib.shape[1]), "height": int(visib.shape[0]),
                "ignore": bool(visib_fract < self.min_visib),
            })


def points_diameter(points) -> float:
    """Exact largest distance between two points: both ends lie on the convex hull, so only its vertices are
    compared, after pruning those that cannot be an end. (blend, and so bpy, is imported here only: the rest
    of this module is plain numpy, which the bpy-free pack contract test loads.)"""
    from .blend import convex_hull_vertices

    points = convex_hull_vertices(np.asarray(points, dtype=np.float64))
    centre = points.mean(axis=0)
    radii = np.linalg.norm(points - centre, axis=1)
    far = points[np.argmax(radii)]
    lower = np.linalg.norm(points - far, axis=1).max()
    candidates = points[radii >= lower - radii.max()]
    best = lower
    for start in range(0, len(candidates), 2048):
        block = candidates[start:start + 2048]
        dist2 = ((block[:, None, :] - candidates[None, :, :]) ** 2).sum(axis=2)
        best = max(best, float(np.sqrt(dist2.max())))
    return best


def models_info_entry(vertices_mm) -> dict:
    """One models_info.json entry: diameter, min_x/y/z and size_x/y/z in mm."""
    vertices_mm = np.asarray(vertices_mm, dtype=np.float64)
    lo, hi = vertices_mm.min(axis=0), vertices_mm.max(axis=0)
    size = hi - lo
    return {
        "diameter": points_diameter(vertices_mm),
        "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
        "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]),
    }


def write_ply_mm(path, vertices_mm, triangles, colors=None, normals=None, texture_uv=None,
                 texture_file: str | None = None) -> Path:
    """Binary little-endian PLY of a triangle mesh in mm, with optional unit vertex normals [N, 3] (nx, ny, nz,
    which bop_toolkit's renderers need), uint8 RGB vertex colours [N, 3], and per-vertex texture coordinates
    [N, 2] (texture_u, texture_v) with the texture image's name beside the file (`comment TextureFile`), as
    BOP's textured models."""
    path = Path(path)
    vertices_mm = np.asarray(vertices_mm, dtype=np.float32)
    triangles = np.asarray(triangles, dtype=np.int32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", "comment units mm"]
    if texture_file is not None:
        header.append(f"comment TextureFile {texture_file}")
    header += [f"element vertex {len(vertices_mm)}", "property float x", "property float y", "property float z"]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        header += ["property float nx", "property float ny", "property float nz"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    if texture_uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        header += ["property float texture_u", "property float texture_v"]
    header += [f"element face {len(triangles)}", "property list uchar int vertex_indices", "end_header"]
    vertex_rows = np.zeros(len(vertices_mm), dtype=fields)
    vertex_rows["x"], vertex_rows["y"], vertex_rows["z"] = vertices_mm.T
    if normals is not None:
        vertex_rows["nx"], vertex_rows["ny"], vertex_rows["nz"] = np.asarray(normals, dtype=np.float32).T
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
        vertex_rows["red"], vertex_rows["green"], vertex_rows["blue"] = colors[:, :3].T
    if texture_uv is not None:
        vertex_rows["texture_u"], vertex_rows["texture_v"] = np.asarray(texture_uv, dtype=np.float32).T
    face_rows = np.zeros(len(triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"], face_rows["v"] = 3, triangles
    return write_atomic(path, ("\n".join(header) + "\n").encode("ascii"), vertex_rows.tobytes(), face_rows.tobytes())
