"""One synthetic tabletop image (numpy only) for segmenter tests: a noisy grey table with a red and a blue
rectangle, their true masks, a depth map and intrinsics."""

import numpy as np
import torch

from cnos_runtime.config import ClassicalConfig
from helpers.synthetic_pack import COLOURS

OBJ_IDS = (3, 5, 7)  # red, green, blue rectangles (synthetic_pack.COLOURS): the pack's objects
K = np.array([[200.0, 0.0, 120.0], [0.0, 200.0, 90.0], [0.0, 0.0, 1.0]])
# The classical proposer at the synthetic images' own width (its default enlarges them to 640 wide, about 15x
# the CPU), where its proposals only feed the stages under test; test_proposals tests the default.
NATIVE_CLASSICAL = ClassicalConfig(input_width=240)
NATIVE_CLASSICAL_ARGS = ["--classical-width", "240"]


def scene():
    """The 240 x 180 image and {obj_id: true mask} of objects 3 (red) and 7 (blue)."""
    rng = np.random.default_rng(0)
    image = np.clip(np.full((180, 240, 3), 120.0) + rng.normal(0, 5, (180, 240, 3)), 0, 255).astype(np.uint8)
    truth = {}
    for obj_id, colour, (rows, cols) in [(3, COLOURS[0], (slice(30, 90), slice(20, 110))),
                                         (7, COLOURS[2], (slice(100, 160), slice(140, 220)))]:
        image[rows, cols] = colour
        truth[obj_id] = np.zeros(image.shape[:2], bool)
        truth[obj_id][rows, cols] = True
    return image, truth


def scene_depth():
    """The table at 600 mm, the two objects at 500 mm."""
    image, truth = scene()
    depth = np.full(image.shape[:2], 600.0, np.float32)
    for mask in truth.values():
        depth[mask] = 500.0
    return depth


def iou(mask: torch.Tensor, truth: np.ndarray) -> float:
    truth = torch.from_numpy(truth)
    return float((mask & truth).sum() / (mask | truth).sum())
