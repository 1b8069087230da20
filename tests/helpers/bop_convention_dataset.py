"""A small BOP dataset written only with bop_toolkit's conventions, by plain json + OpenCV (no project code).

What it holds, on purpose (docs/bop_datasets_format.md, dataset_params.py, calc_gt_info.py):
- objects 1, 5, 8 (box models in mm, origin at the 3D bounding-box centre, ASCII PLY with normals);
- `test/000048` (colour `rgb/*.png`, depth scale 0.1) and `test/000049` (one-channel `gray/*.tif` as ITODD,
  depth scale 1.0), sparse image ids, `scene_camera.json` without `cam_R_w2c`/`cam_t_w2c`;
- truncated instances (their `visib_fract` counts the silhouette outside the image, as calc_gt_info's larger
  canvas does), an instance seen < 10% (ignored in evaluation), one hidden completely (empty masks);
- `scene_gt_info.json` boxes by calc_2d_bbox (width = last - first column, from the untruncated silhouette);
- `test_targets_bop19.json` (instances with visib_fract >= 0.1; image 9 of scene 49 left out) and
  `test_targets_bop24.json` (every image);
- `train_pbr/000000` with `.jpg` images (one instance each, seen from the 12 icosahedron vertices).

Objects are grey levels, with stripes across (5) or along (8), so colour and grey scenes look alike to a
descriptor.
`crafted_results` builds results files meant to stress the evaluation; `python bop_convention_dataset.py OUT`
writes the dataset and those files (how the golden values in test_bop_conformance.py were computed).
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as mask_utils

W, H = 192, 144
K = np.array([[280.0, 0.0, 95.5], [0.0, 280.0, 71.5], [0.0, 0.0, 1.0]])
BOXES = {1: (40.0, 40.0, 40.0), 5: (70.0, 30.0, 16.0), 8: (24.0, 24.0, 70.0)}  # sizes in mm
GREY = {1: 190, 5: 120, 8: 140}
STRIPES = {5: 1, 8: 0}  # white stripes every 3 px along this image axis (0: horizontal, 1: vertical)
BACKGROUND = 100
SCENES = {48: {"folder": "rgb", "ext": ".png", "depth_scale": 0.1, "im_ids": (3, 17, 250)},
          49: {"folder": "gray", "ext": ".tif", "depth_scale": 1.0, "im_ids": (0, 9, 1024)}}
LEFT_OUT_OF_BOP19 = (49, 9)

# Per image, far to near: (obj_id, viewing direction, shift of the object in the camera frame (mm), distance).
LAYOUTS = {
    (48, 3): [(1, (1, -2, 1.5), (-55, 0, 0), 420), (5, (0, -1, 2), (0, 5, 0), 400), (8, (2, 1, 1), (55, 0, 0), 380)],
    (48, 17): [(8, (-1, -2, 1), (-10, 0, 0), 430), (1, (1, 1, 1), (5, 0, 0), 360), (5, (1, -1, 3), (-150, 40, 0), 350)],
    (48, 250): [(5, (2, -1, 2), (-8, -4, 0), 450), (1, (0, -2, 1), (0, 0, 0), 330),
                (8, (-1, 1, 2), (175, -10, 0), 390)],
    (49, 0): [(1, (1, -1, 1), (-50, 10, 0), 400), (8, (0, -1, 1), (40, 0, 0), 420), (5, (1, 2, 2), (0, -90, 0), 300)],
    (49, 9): [(5, (-2, -1, 1), (0, 0, 0), 440), (8, (1, -2, 2), (-60, 0, 0), 380), (1, (2, 2, 1), (60, 5, 0), 350)],
    (49, 1024): [(8, (1, 0, 2), (-3, 2, 0), 460), (5, (-1, -1, 1), (0, 0, 0), 340), (1, (1, -1, 2), (-130, 0, 0), 360)],
}


def box_vertices(obj_id: int) -> np.ndarray:
    half = np.array(BOXES[obj_id]) / 2
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half


BOX_FACES = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
             (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]


def icosahedron_directions() -> np.ndarray:
    phi = (1 + 5 ** 0.5) / 2
    points = [(0, a, b * phi) for a in (-1, 1) for b in (-1, 1)]
    points = points + [(p[1], p[2], p[0]) for p in points] + [(p[2], p[0], p[1]) for p in points]
    points = np.array(points, float)
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def pose_from(direction, distance: float, shift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Model-to-camera R, t of a camera looking at the model origin from `direction` (OpenCV axes); the
    object is then moved by `shift` in the camera frame."""
    forward = -np.asarray(direction, float) / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return R, np.array([0.0, 0.0, distance]) + np.asarray(shift, float)


def silhouette(obj_id: int, R, t, canvas_scale: int = 3) -> np.ndarray:
    """The full silhouette on a canvas `canvas_scale` times the image size, centred on it, as calc_gt_info."""
    offset = np.array([(canvas_scale - 1) // 2 * W, (canvas_scale - 1) // 2 * H])
    uvw = (box_vertices(obj_id) @ R.T + t) @ K.T
    uv = uvw[:, :2] / uvw[:, 2:] + offset
    canvas = np.zeros((canvas_scale * H, canvas_scale * W), np.uint8)
    cv2.fillConvexPoly(canvas, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, cv2.LINE_8, shift=4)
    return canvas.astype(bool)


def calc_2d_bbox(mask: np.ndarray, offset=(0, 0)) -> list[int]:
    """bop_toolkit's calc_2d_bbox convention: [x_min, y_min, x_max - x_min, y_max - y_min]; -1s if empty."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    xs, ys = xs - offset[0], ys - offset[1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def render_image(instances, rng: np.random.RandomState):
    """Draw instances far to near. Returns grey image, depth (mm), amodal/visible masks and GT info."""
    image = np.full((H, W), BACKGROUND, np.uint8) + rng.randint(0, 6, (H, W)).astype(np.uint8)
    depth = np.zeros((H, W), np.float64)
    large = [silhouette(obj_id, R, t) for obj_id, R, t in instances]
    amodals = [mask[H:2 * H, W:2 * W] for mask in large]
    visibles, infos = [], []
    for index, ((obj_id, _, t), full, amodal) in enumerate(zip(instances, large, amodals, strict=True)):
        visible = amodal.copy()
        for nearer in amodals[index + 1:]:
            visible &= ~nearer
        image[visible] = GREY[obj_id]
        if obj_id in STRIPES:
            axis = STRIPES[obj_id]
            stripes = (np.arange(H)[:, None] if axis == 0 else np.arange(W)[None, :]) // 3 % 2 == 0
            image[visible & stripes] = 255
        depth[amodal] = t[2]  # nearer instances overwrite: depth is the visible surface
        visibles.append(visible)
        px_all = int(full.sum())
        infos.append({"bbox_obj": calc_2d_bbox(full, (W, H)) if visible.any() else [-1, -1, -1, -1],
                      "bbox_visib": calc_2d_bbox(visible), "px_count_all": px_all,
                      "px_count_valid": int(amodal.sum()), "px_count_visib": int(visible.sum()),
                      "visib_fract": float(visible.sum() / px_all) if px_all else 0.0})
    return image, depth, amodals, visibles, infos


def _write(path: Path, image: np.ndarray, params=()) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image, list(params)), path


def _save_json(path: Path, content) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=1, sort_keys=True))


def _mask_png(mask: np.ndarray) -> np.ndarray:
    return mask.astype(np.uint8) * 255


def write_models(root: Path) -> None:
    models_info = {}
    for obj_id, size in BOXES.items():
        vertices = box_vertices(obj_id)
        normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
        lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}",
                 *[f"property float {a}" for a in ("x", "y", "z", "nx", "ny", "nz")],
                 f"element face {len(BOX_FACES)}", "property list uchar int vertex_indices", "end_header"]
        lines += [" ".join(f"{v:.4f}" for v in (*p, *n)) for p, n in zip(vertices, normals, strict=True)]
        lines += [f"3 {a} {b} {c}" for a, b, c in BOX_FACES]
        (root / "models").mkdir(parents=True, exist_ok=True)
        (root / "models" / f"obj_{obj_id:06d}.ply").write_text("\n".join(lines) + "\n")
        low = vertices.min(0)
        models_info[str(obj_id)] = {"diameter": float(np.linalg.norm(size)),
                                    **{f"min_{a}": float(low[i]) for i, a in enumerate("xyz")},
                                    **{f"size_{a}": float(size[i]) for i, a in enumerate("xyz")}}
    _save_json(root / "models" / "models_info.json", models_info)


def write_scene(split_dir: Path, scene_id: int, images: dict, folder: str, ext: str, depth_scale: float,
                grey_to_rgb: bool, rng: np.random.RandomState, jpg: bool = False) -> dict:
    """images: {im_id: [(obj_id, R, t), ...] far to near}; returns {im_id: GT info list}."""
    scene = split_dir / f"{scene_id:06d}"
    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    for im_id, instances in images.items():
        image, depth, amodals, visibles, infos = render_image(instances, rng)
        if grey_to_rgb:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        _write(scene / folder / f"{im_id:06d}{ext}", image, (cv2.IMWRITE_JPEG_QUALITY, 95) if jpg else ())
        _write(scene / "depth" / f"{im_id:06d}.png", np.round(depth / depth_scale).astype(np.uint16))
        for gt_id, (amodal, visible) in enumerate(zip(amodals, visibles, strict=True)):
            _write(scene / "mask" / f"{im_id:06d}_{gt_id:06d}.png", _mask_png(amodal))
            _write(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", _mask_png(visible))
        scene_camera[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": depth_scale}
        scene_gt[str(im_id)] = [{"obj_id": obj_id, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist()}
                                for obj_id, R, t in instances]
        scene_gt_info[str(im_id)] = infos
    _save_json(scene / "scene_camera.json", scene_camera)
    _save_json(scene / "scene_gt.json", scene_gt)
    _save_json(scene / "scene_gt_info.json", scene_gt_info)
    return {im_id: infos for im_id, infos in zip(images, scene_gt_info.values(), strict=True)}


def write_dataset(root: str | Path, train_pbr: bool = True) -> Path:
    """Write the dataset into `root` (its folder name is the dataset name); returns `root`."""
    root = Path(root)
    rng = np.random.RandomState(10)
    write_models(root)
    bop19, bop24 = [], []
    for scene_id, spec in SCENES.items():
        images = {}
        for im_id in spec["im_ids"]:
            images[im_id] = []
            for obj_id, direction, shift, distance in LAYOUTS[scene_id, im_id]:
                R, t = pose_from(direction, distance, shift)
                images[im_id].append((obj_id, R, t))
        infos = write_scene(root / "test", scene_id, images, spec["folder"], spec["ext"], spec["depth_scale"],
                            grey_to_rgb=spec["folder"] == "rgb", rng=rng)
        for im_id in spec["im_ids"]:
            bop24.append({"im_id": im_id, "scene_id": scene_id})
            if (scene_id, im_id) == LEFT_OUT_OF_BOP19:
                continue
            counts = {}
            for (obj_id, _, _), info in zip(images[im_id], infos[im_id], strict=True):
                if info["visib_fract"] >= 0.1:
                    counts[obj_id] = counts.get(obj_id, 0) + 1
            bop19 += [{"im_id": im_id, "inst_count": n, "obj_id": o, "scene_id": scene_id}
                      for o, n in sorted(counts.items())]
    _save_json(root / "test_targets_bop19.json", bop19)
    _save_json(root / "test_targets_bop24.json", bop24)
    if train_pbr:
        images, im_id = {}, 0
        for obj_id in BOXES:
            for direction in icosahedron_directions():
                R, t = pose_from(direction + 0.03 * rng.randn(3), 300.0)
                images[im_id] = [(obj_id, R, t)]
                im_id += 1
        write_scene(root / "train_pbr", 0, images, "rgb", ".jpg", 0.1, grey_to_rgb=True, rng=rng, jpg=True)
    return root


# ---------------------------------------------------------------------------------------------------------
# Crafted results


def read_masks(root: Path, scene_id: int, im_id: int, kind: str = "mask_visib") -> list[np.ndarray]:
    folder = root / "test" / f"{scene_id:06d}" / kind
    paths = sorted(folder.glob(f"{im_id:06d}_*.png"))
    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) > 0 for p in paths]


def uncompressed_rle(mask: np.ndarray) -> dict:
    flat = mask.ravel(order="F")
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], changes, [flat.size]])).tolist()
    return {"counts": ([0] if flat[0] else []) + counts, "size": [H, W]}


def compressed_rle(mask: np.ndarray) -> dict:
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"counts": rle["counts"].decode("ascii"), "size": [H, W]}


def coco_box(mask: np.ndarray) -> list[int]:
    """COCO's box of a mask (as pycocotools' toBbox / bop_toolkit's bbox_from_binary_mask): width = columns."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def crafted_results(root: str | Path, variant: str) -> list[dict]:
    """Results over the test split. "a": every entry has a bbox, uncompressed RLE and one time per image (so
    pycocotools takes detection areas from the boxes); "b": no bbox (areas from the masks), compressed RLE
    for every other entry, no time at all.

    Both have: a perturbed detection (eroded, dilated or shifted mask) per GT instance, some with the wrong
    label; detections of ignored (visib < 0.1) instances; 130 detections in image (48, 17); detections in
    an image outside the BOP-19 targets and in an image id the dataset does not have."""
    root = Path(root)
    rng = np.random.RandomState({"a": 1, "b": 2}[variant])
    obj_ids = sorted(BOXES)
    results = []

    def add(scene_id, im_id, obj_id, mask, score):
        entry = {"scene_id": scene_id, "image_id": im_id, "category_id": int(obj_id), "score": round(score, 4)}
        if variant == "a":
            entry["bbox"] = coco_box(mask)
        entry["segmentation"] = (compressed_rle(mask) if variant == "b" and len(results) % 2
                                 else uncompressed_rle(mask))
        if variant == "a":
            entry["time"] = 0.25 + 0.01 * (scene_id + im_id % 7)
        results.append(entry)

    kernel = np.ones((3, 3), np.uint8)
    for scene_id, spec in SCENES.items():
        scene_gt = json.loads((root / "test" / f"{scene_id:06d}" / "scene_gt.json").read_text())
        for im_id in spec["im_ids"]:
            gts = scene_gt[str(im_id)]
            for gt, visible in zip(gts, read_masks(root, scene_id, im_id), strict=True):
                if not visible.any():
                    continue
                choice = rng.randint(4)
                mask = visible.astype(np.uint8)
                if choice == 0:
                    mask = cv2.erode(mask, kernel)
                elif choice == 1:
                    mask = cv2.dilate(mask, kernel, iterations=2)
                elif choice == 2:
                    mask = np.roll(mask, int(rng.randint(-4, 5)), axis=1)
                mask = mask.astype(bool) if mask.any() else visible
                label = gt["obj_id"] if rng.rand() > 0.2 else obj_ids[rng.randint(len(obj_ids))]
                add(scene_id, im_id, label, mask, 0.3 + 0.7 * rng.rand())
            for _ in range(rng.randint(1, 4)):  # false positives: random rectangles
                x, y = rng.randint(0, W - 12), rng.randint(0, H - 12)
                mask = np.zeros((H, W), bool)
                mask[y:y + rng.randint(4, 12), x:x + rng.randint(4, 12)] = True
                add(scene_id, im_id, obj_ids[rng.randint(3)], mask, rng.rand())
    # Many detections in one image: 110 of object 1 (COCOeval keeps its top 100), then 20 of object 8 scored
    # below all of them, so that a cut at 100 per image (which eval_bop22_coco does not make) would drop them.
    masks = read_masks(root, 48, 17)
    for k in range(130):
        if k < 110:
            add(48, 17, 1, np.roll(masks[k % 2], (k % 9) - 4, axis=1), 0.05 + 0.9 * rng.rand())
        else:
            add(48, 17, 8, np.roll(masks[0], k % 5 - 2, axis=0), 0.04 * rng.rand())
    # Off-target: the image left out of BOP-19 targets (in BOP-24 ones), and an image id not in the dataset.
    for mask in read_masks(root, *LEFT_OUT_OF_BOP19)[:2]:
        add(*LEFT_OUT_OF_BOP19, 5, mask, 0.99)
    add(48, 4, 1, masks[0], 0.98)
    return results


def write_results(root: str | Path, out_dir: str | Path) -> list[Path]:
    """The two crafted files, named for bop_toolkit: `a` as .json, `b` as .json.gz."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path_a = out_dir / "crafta_ycbv-test.json"
    path_a.write_text(json.dumps(crafted_results(root, "a")))
    path_b = out_dir / "craftb_ycbv-test.json.gz"
    with gzip.open(path_b, "wt", encoding="utf-8") as handle:
        json.dump(crafted_results(root, "b"), handle)
    return [path_a, path_b]


if __name__ == "__main__":
    out = Path(sys.argv[1])
    dataset = write_dataset(out / "datasets" / "ycbv", train_pbr=False)
    print(write_results(dataset, out / "results"))
