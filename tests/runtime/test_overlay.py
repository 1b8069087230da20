"""Overlays: per-object tint inside the mask, contour on its border, a label, an atomic PNG."""

import numpy as np
import torch
from PIL import Image

from cnos_runtime.overlay import MASK_OPACITY, draw_overlay, object_colour, save_overlay
from cnos_runtime.segmenter import Detections


def two_detections():
    masks = torch.zeros(2, 120, 160, dtype=torch.bool)
    masks[0, 40:100, 20:70] = True
    masks[1, 40:100, 100:150] = True
    return Detections(masks=masks, boxes=torch.tensor([[20.0, 40, 70, 100], [100.0, 40, 150, 100]]),
                      obj_ids=torch.tensor([1, 4]), scores=torch.tensor([0.87, 0.5]))


def test_masks_are_tinted_in_their_object_colour_and_outlined():
    image = np.full((120, 160, 3), 100, np.uint8)
    detections = two_detections()
    overlay = draw_overlay(image, detections)
    assert overlay.shape == image.shape and overlay.dtype == np.uint8
    for index, (row, col) in enumerate([(80, 45), (80, 125)]):
        expected = (1 - MASK_OPACITY) * 100 + MASK_OPACITY * np.array(object_colour(int(detections.obj_ids[index])))
        assert np.abs(overlay[row, col].astype(float) - expected).max() <= 1
        assert tuple(overlay[99, col]) == object_colour(int(detections.obj_ids[index]))  # contour on the border
    assert object_colour(1) != object_colour(4)
    assert (overlay[110:, :] == 100).all()  # below every detection and label: untouched


def test_label_is_drawn_above_the_box():
    image = np.full((120, 160, 3), 100, np.uint8)
    overlay = draw_overlay(image, two_detections())
    label_band = overlay[25:39, 20:70]
    assert (label_band != 100).any(axis=-1).mean() > 0.3  # the filled label box "obj 1 0.87"


def test_no_detections_leaves_the_image_unchanged():
    image = np.random.default_rng(0).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    empty = Detections(masks=torch.zeros(0, 30, 40, dtype=torch.bool), boxes=torch.zeros(0, 4),
                       obj_ids=torch.zeros(0, dtype=torch.int64), scores=torch.zeros(0))
    assert np.array_equal(draw_overlay(image, empty), image)


def test_save_writes_a_png_atomically(tmp_path):
    image = np.full((120, 160, 3), 100, np.uint8)
    path = save_overlay(tmp_path / "vis" / "000001.png", image, two_detections())
    assert np.array_equal(np.asarray(Image.open(path).convert("RGB")), draw_overlay(image, two_detections()))
    assert [p.name for p in path.parent.iterdir()] == ["000001.png"]
