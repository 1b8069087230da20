"""The fixed input of the reference-geometry golden test, shared by test_cnos_reference.py and
golden/make_cnos_reference.py.

A 96 x 128 scene of random 8-pixel blocks with two template views pasted in, 15 proposal masks (the pasted
objects, shifted and overlapping copies for the NMS, small ones around the filter's cut), a 2-object x 6-view
template set (obj ids 1 and 5, black outside the masks) and a fixed "network": 14 x 14 average pooling of the
crop, then a random 768 x 32 projection. Everything comes from numpy's PCG64 with fixed seeds.
"""

from __future__ import annotations

import numpy as np
import torch

OBJ_IDS = (1, 5)
HEIGHT, WIDTH = 96, 128


def _blob(rng, height, width):
    yy, xx = np.mgrid[:height, :width]
    cy, cx = height / 2 + rng.uniform(-2, 2), width / 2 + rng.uniform(-2, 2)
    ry, rx = height * rng.uniform(0.3, 0.45), width * rng.uniform(0.3, 0.45)
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def templates() -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB [2, 6, 40, 40, 3] (black outside the masks) and bool masks [2, 6, 40, 40]."""
    rng = np.random.default_rng(11)
    rgbs = np.zeros((2, 6, 40, 40, 3), np.uint8)
    masks = np.zeros((2, 6, 40, 40), bool)
    for obj in range(2):
        base = rng.integers(0, 256, (5, 5, 3))
        for view in range(6):
            texture = np.kron(np.roll(base, view, axis=obj), np.ones((8, 8, 1))).astype(np.uint8)
            masks[obj, view] = _blob(rng, 40, 40)
            rgbs[obj, view] = texture * masks[obj, view][..., None]
    return rgbs, masks


def scene() -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB [96, 128, 3] and the proposal masks bool [15, 96, 128]."""
    rng = np.random.default_rng(12)
    image = np.kron(rng.integers(0, 256, (12, 16, 3)), np.ones((8, 8, 1))).astype(np.uint8)
    rgbs, template_masks = templates()
    masks = []
    for obj, view, y, x in ((0, 1, 6, 8), (1, 2, 40, 70), (0, 3, 50, 10)):
        image[y:y + 40, x:x + 40][template_masks[obj, view]] = rgbs[obj, view][template_masks[obj, view]]
        mask = np.zeros((HEIGHT, WIDTH), bool)
        mask[y:y + 40, x:x + 40] = template_masks[obj, view]
        masks.append(mask)
        for dy, dx in ((2, 3), (-3, 1)):  # overlapping, shifted copies: the NMS keeps one of each group
            masks.append(np.roll(mask, (dy, dx), axis=(0, 1)))
    for y0, x0, y1, x1 in ((30, 50, 36, 56), (70, 100, 75, 105), (5, 90, 12, 120), (80, 60, 95, 64),
                           (20, 100, 50, 126)):
        mask = np.zeros((HEIGHT, WIDTH), bool)
        mask[y0:y1, x0:x1] = True
        masks.append(mask)
    # 6 x 6 px box: 36 / 12288 = 0.0029 of the image passes the 0.0025 cut, the reference's 5 x 5 (0.0020) not.
    assert masks[9].sum() == 36
    masks.append(np.zeros((HEIGHT, WIDTH), bool))
    masks[-1][60:62, 20:60] = True  # 2 x 40: the reference cuts a 1 x 39 crop from it
    return image, np.stack(masks)


class PooledProjection(torch.nn.Module):
    """The fixed test "network": [N, 3, 224, 224] -> 14 x 14 average pooling -> 768 -> random 32-d projection."""

    def __init__(self):
        super().__init__()
        weight = np.random.default_rng(13).standard_normal((768, 32)).astype(np.float32)
        self.register_buffer("weight", torch.from_numpy(weight))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(crops, 14).flatten(1) @ self.weight
