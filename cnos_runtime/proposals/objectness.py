"""The learned proposer's objectness score: is a decoded candidate region a whole object?

Each candidate is described by cheap numbers that decoding already has (`region_features`): the network's
foreground and interior-distance probabilities inside the region, on its own border and in a ring just
outside it (a region cut through an object has high interior values on its border and foreground outside
it), its level, scale, size, shape, whether it is a join of two regions, and the heuristic score. A two-layer
MLP (`Objectness`, trained by `train_proposer.objectness` on the training renders' candidates against their
ground-truth masks) maps them to the expected IoU with the best-matching object. Its weights ship beside the
proposer's (`weights/proposer_objectness.safetensors`, sha256 in `weights.SHIPPED`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CnosError

WEIGHTS_FILE = Path(__file__).with_name("weights") / "proposer_objectness.safetensors"
FEATURES = ("score", "foreground_mean", "interior_peak", "interior_mean", "border_interior", "ring_foreground",
            "ring_interior", "level", "scale", "log_area", "fill", "log_aspect", "merged", "at_image_border")
RING = 2  # pixels of the ring outside the region
_RING_KERNEL = np.ones((2 * RING + 1, 2 * RING + 1), np.uint8)
_BORDER_KERNEL = np.ones((3, 3), np.uint8)


def region_features(crop: np.ndarray, top: int, left: int, foreground: np.ndarray, interior: np.ndarray,
                    score: float, level: float, scale: float, merged: bool) -> np.ndarray:
    """The FEATURES (float32) of the bool `crop` at (top, left) of the float32 probability maps `foreground`
    and `interior` (of one size), its heuristic `score`; `scale`: the width the maps came from over the
    largest width."""
    height, width = foreground.shape
    rows, cols = crop.shape
    bottom, right = top + rows, left + cols
    # the window grown by RING pixels (clipped to the maps) holds the region, its border and the ring outside
    t, b, lft, r = max(0, top - RING), min(height, bottom + RING), max(0, left - RING), min(width, right + RING)
    mask = np.zeros((b - t, r - lft), np.uint8)
    mask[top - t:top - t + rows, left - lft:left - lft + cols] = crop
    fg, inner = foreground[t:b, lft:r], interior[t:b, lft:r]
    inside = mask[top - t:top - t + rows, left - lft:left - lft + cols]
    border = cv2.subtract(inside, cv2.erode(inside, _BORDER_KERNEL, borderType=cv2.BORDER_CONSTANT, borderValue=(0.0,)))
    ring = cv2.subtract(cv2.dilate(mask, _RING_KERNEL), mask)
    in_window = inner[top - t:top - t + rows, left - lft:left - lft + cols]
    area = cv2.countNonZero(inside)
    return np.array([
        score, cv2.mean(fg, mask)[0], cv2.minMaxLoc(in_window, inside)[1], cv2.mean(inner, mask)[0],
        cv2.mean(in_window, border)[0], cv2.mean(fg, ring)[0], cv2.mean(inner, ring)[0],
        level, scale, np.log(area / (height * width)), area / crop.size, abs(np.log(rows / cols)), float(merged),
        float(top == 0 or left == 0 or bottom == height or right == width),
    ], np.float32)


@dataclass(frozen=True)
class Objectness:
    """x -> sigmoid(w2 . relu(W1 (x - mean) / std + b1) + b2): the expected IoU of a candidate with its object."""

    mean: np.ndarray
    std: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray

    def __call__(self, features: np.ndarray) -> np.ndarray:
        """Scores in (0, 1) of features [N, len(FEATURES)]."""
        hidden = np.maximum(((features - self.mean) / self.std) @ self.w1.T + self.b1, 0)
        return 1.0 / (1.0 + np.exp(-(hidden @ self.w2.T + self.b2)[:, 0]))

    def state(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).astype(np.float32) for name in ("mean", "std", "w1", "b1", "w2", "b2")}

    @classmethod
    def load(cls, path: str | Path | None = None) -> Objectness:
        """The shipped model (sha256 checked against `weights.SHIPPED`) or that of a safetensors file."""
        from safetensors.numpy import load_file

        from ..weights import SHIPPED, sha256_file

        path = Path(path) if path is not None else WEIGHTS_FILE
        if not path.is_file():
            raise CnosError(f"{path}: objectness weights not found")
        if path == WEIGHTS_FILE and sha256_file(path) != SHIPPED[path.name]:
            raise CnosError(f"{path}: sha256 is not the shipped weights' {SHIPPED[path.name]}; reinstall the package")
        try:
            state = load_file(str(path))
            model = cls(**{name: state[name].astype(np.float32) for name in ("mean", "std", "w1", "b1", "w2", "b2")})
        except Exception as error:  # a truncated file, a missing tensor
            raise CnosError(f"{path}: not objectness weights ({' '.join(str(error).split())[:200]})") from None
        if model.w1.shape[1:] != (len(FEATURES),) or model.mean.shape != (len(FEATURES),):
            raise CnosError(f"{path}: objectness weights for {model.w1.shape[1]} features, "
                            f"this version has {len(FEATURES)}")
        return model
