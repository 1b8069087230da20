"""The fixed input on which golden/sam6d_reference.json was computed by SAM-6D's own scoring code
(benchmarks/sam6d_reference.py) and on which test_sam6d_reference.py runs `--scoring sam6d`.

Needs numpy and torch only. A 160 x 120 image with 8 proposals, 2 objects x 6 templates, 24-dim descriptors
and 4 x 4 patches of 14 px (crops of 56 px):

- Every proposal's mask spans a 57 x 57 box, last pixel inclusive, whose last row and column are full. The
  project's "cnos" crop (SAM's box read as exclusive, as the CNOS reference does) is then the box's first
  56 x 56 pixels at scale 1, so the crop masks that SAM-6D is given (`crop_masks` here) are known exactly.
- Inside a crop, each patch is covered by 0, 49, 97, 98 (exactly half), 99, 147 or 196 of its 196 pixels;
  template masks likewise.
- Descriptors are normal draws (patch tokens negative as often as positive, as DINOv2's), the proposals'
  near their object's templates; one proposal opposes every template (dropped by the semantic threshold).
- Two proposals of the same object sit 34 px apart: their inclusive boxes overlap with IoU 22 / 90 = 0.244,
  under SAM-6D's NMS threshold 0.25, their exclusive ones with 23 / 91 = 0.253, over it.
- Depth: a slanted plane about 550 mm away with holes (0 = missing) inside the masks. The models are
  180 x 120 x 90 mm boxes (256 surface points) whose origin is off their centre; the templates' rotations are
  the same for both objects (SAM-6D keeps one pose per template index).
"""

from __future__ import annotations

import numpy as np
import torch

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
OBJECTS, VIEWS, DIM, PATCH, GRID, CROP = 2, 6, 24, 14, 4, 56
COVERAGES = (0, 49, 97, 98, 99, 147, 196)
# (x0, y0) of each proposal's 57 x 57 box, its object and template (None: opposes everything)
PROPOSALS = ((10, 8, 0, 1), (44, 8, 0, 1), (90, 20, 1, 4), (95, 50, 1, 2), (20, 55, 0, 3), (60, 40, 1, 0),
             (100, 5, 0, 5), (30, 30, None, None))
SEMANTIC_THRESHOLD, VISIBLE_THRESHOLD, NMS_IOU = 0.2, 0.5, 0.25


def _patch_mask(rng: np.random.Generator) -> np.ndarray:
    """A 56 x 56 crop mask whose patches are covered by COVERAGES pixels (row-major within the patch)."""
    mask = np.zeros((CROP, CROP), bool)
    for row in range(GRID):
        for col in range(GRID):
            patch = np.zeros(PATCH * PATCH, bool)
            patch[: rng.choice(COVERAGES)] = True
            mask[row * PATCH:(row + 1) * PATCH, col * PATCH:(col + 1) * PATCH] = patch.reshape(PATCH, PATCH)
    return mask


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _box_points(rng: np.random.Generator, count: int = 256) -> np.ndarray:
    """Points on the surface of a 180 x 120 x 90 mm box, its centre at (25, -10, 15) mm from the origin."""
    half = np.array([90.0, 60.0, 45.0])
    points = rng.uniform(-1, 1, size=(count, 3)) * half
    axis = rng.integers(0, 3, count)
    points[np.arange(count), axis] = np.sign(rng.uniform(-1, 1, count)) * half[axis]
    return points + np.array([25.0, -10.0, 15.0])


def scene() -> dict[str, torch.Tensor]:
    """Every input, as tensors (float32 unless said otherwise)."""
    rng = np.random.default_rng(2024)
    template_cls = rng.normal(size=(OBJECTS, VIEWS, DIM))
    template_tokens = rng.normal(size=(OBJECTS, VIEWS, GRID * GRID, DIM))
    template_masks = np.stack([[_patch_mask(rng) for _ in range(VIEWS)] for _ in range(OBJECTS)])
    rotations = np.stack([_rotation(rng) for _ in range(VIEWS)])
    points = np.stack([_box_points(rng) for _ in range(OBJECTS)])

    masks = np.zeros((len(PROPOSALS), H, W), bool)
    crops = np.zeros((len(PROPOSALS), CROP, CROP), bool)
    cls = np.zeros((len(PROPOSALS), DIM))
    tokens = np.zeros((len(PROPOSALS), GRID * GRID, DIM))
    for i, (x0, y0, obj, view) in enumerate(PROPOSALS):
        crops[i] = _patch_mask(rng)
        masks[i, y0:y0 + CROP, x0:x0 + CROP] = crops[i]
        masks[i, y0 + CROP, x0:x0 + CROP + 1] = True  # the box's last row and column
        masks[i, y0:y0 + CROP + 1, x0 + CROP] = True
        if obj is None:
            cls[i] = -template_cls.mean(axis=(0, 1)) * 10
            tokens[i] = rng.normal(size=(GRID * GRID, DIM))
        else:
            cls[i] = template_cls[obj, view] + 0.3 * rng.normal(size=DIM)
            tokens[i] = template_tokens[obj, view][rng.permutation(GRID * GRID)] + 0.8 * rng.normal(
                size=(GRID * GRID, DIM))
    v, u = np.mgrid[0:H, 0:W]
    depth = 520.0 + 0.4 * u + 0.2 * v
    depth[rng.uniform(size=(H, W)) < 0.15] = 0.0
    boxes = np.array([[x0, y0, x0 + CROP + 1, y0 + CROP + 1] for x0, y0, _, _ in PROPOSALS])  # max exclusive

    def t(array, dtype=torch.float32):
        return torch.from_numpy(np.ascontiguousarray(array)).to(dtype)

    return {"K": t(K), "depth": t(depth), "masks": t(masks, torch.bool), "crop_masks": t(crops),
            "boxes": t(boxes, torch.int64), "cls": t(cls), "tokens": t(tokens), "template_cls": t(template_cls),
            "template_tokens": t(template_tokens), "template_masks": t(template_masks),
            "rotations": t(rotations), "points": t(points)}
