"""Overlays: per-object tint inside the mask, contour on its border, a label, an atomic PNG."""

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from PIL import Image

from cnos_runtime.config import OverlayConfig
from cnos_runtime.errors import CnosError
from cnos_runtime.masks import MaskRegions
from cnos_runtime.overlay import MASK_OPACITY, draw_overlay, object_colour, save_overlay, selected
from cnos_runtime.segmenter import Detections

EVERY = OverlayConfig(score_threshold=0.0)


def two_detections():
    masks = torch.zeros(2, 120, 160, dtype=torch.bool)
    masks[0, 40:100, 20:70] = True
    masks[1, 40:100, 100:150] = True
    return Detections(MaskRegions.from_masks(masks), boxes=torch.tensor([[20.0, 40, 70, 100], [100.0, 40, 150, 100]]),
                      obj_ids=torch.tensor([1, 4]), scores=torch.tensor([0.87, 0.8]))


def test_masks_are_tinted_in_their_object_colour_and_outlined():
    image = np.full((120, 160, 3), 100, np.uint8)
    detections = two_detections()
    overlay = draw_overlay(image, detections, config=EVERY)
    assert overlay.shape == image.shape and overlay.dtype == np.uint8
    for index, (row, col) in enumerate([(80, 45), (80, 125)]):
        expected = (1 - MASK_OPACITY) * 100 + MASK_OPACITY * np.array(object_colour(int(detections.obj_ids[index])))
        assert np.abs(overlay[row, col].astype(float) - expected).max() <= 1
        assert tuple(overlay[99, col]) == object_colour(int(detections.obj_ids[index]))  # contour on the border
    assert object_colour(1) != object_colour(4)
    assert (overlay[110:, :] == 100).all()  # below every detection and label: untouched


def test_label_is_drawn_above_the_box():
    image = np.full((120, 160, 3), 100, np.uint8)
    overlay = draw_overlay(image, two_detections(), config=EVERY)
    label_band = overlay[25:39, 20:70]
    assert (label_band != 100).any(axis=-1).mean() > 0.3  # the filled label box "obj 1 0.87"


def test_no_detections_leaves_the_image_unchanged():
    image = np.random.default_rng(0).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    empty = Detections(MaskRegions.empty((30, 40)), boxes=torch.zeros(0, 4),
                       obj_ids=torch.zeros(0, dtype=torch.int64), scores=torch.zeros(0))
    assert np.array_equal(draw_overlay(image, empty), image)


def test_save_writes_a_png_atomically(tmp_path):
    image = np.full((120, 160, 3), 100, np.uint8)
    path = save_overlay(tmp_path / "vis" / "000001.png", image, two_detections(), config=EVERY)
    assert np.array_equal(np.asarray(Image.open(path).convert("RGB")), draw_overlay(image, two_detections(),
                                                                                     config=EVERY))
    assert [p.name for p in path.parent.iterdir()] == ["000001.png"]


def scene_detections(height: int, width: int):
    """Three objects across the image, two detections each: one at 0.9 / 0.6 / 0.8, one at 0.3 / 0.2 / 0.4."""
    masks = torch.zeros(6, height, width, dtype=torch.bool)
    boxes = []
    for index in range(6):
        x0, y0 = (index % 3) * width // 3 + width // 12, (index // 3) * height // 2 + height // 6
        x1, y1 = x0 + width // 6, y0 + height // 4
        masks[index, y0:y1, x0:x1] = True
        boxes.append([x0, y0, x1, y1])
    return Detections(MaskRegions.from_masks(masks), boxes=torch.tensor(boxes, dtype=torch.float32),
                      obj_ids=torch.tensor([1, 2, 5, 1, 2, 5]), scores=torch.tensor([0.9, 0.6, 0.8, 0.3, 0.2, 0.4]))


def tinted(overlay, image, detections, index):
    rows, cols = np.nonzero(full_masks(detections.regions)[index].numpy())
    return (overlay[rows[len(rows) // 2], cols[len(cols) // 2]] != image[0, 0]).any()


def legend_rows(overlay):
    """Swatch colours down the legend's swatch column (the left margin of a left-hand box)."""
    scale = max(0.35, max(overlay.shape[:2]) / 1280)
    column = overlay[:, max(2, round(8 * scale)) + max(4, round(16 * scale)) // 2]
    colours = [tuple(pixel) for pixel in column]
    found = []
    for colour in colours:
        if colour in {object_colour(obj_id) for obj_id in (1, 2, 5)} and colour not in found:
            found.append(colour)
    return found


def label_height(overlay, detections, index):
    """Height of the filled label box above a detection's box, in its object's colour."""
    x0, y0 = int(detections.boxes[index][0]), int(detections.boxes[index][1])
    colour = object_colour(int(detections.obj_ids[index]))
    column = overlay[:y0 + 1, x0]
    rows = [row for row in range(len(column)) if tuple(column[row]) == colour]
    return max(rows) - min(rows) + 1


@pytest.mark.parametrize("size", [(240, 320), (1080, 1920)])
def test_overlays_draw_confident_detections_with_a_legend_at_any_size(size):
    image = np.full((*size, 3), 100, np.uint8)
    detections = scene_detections(*size)
    overlay = draw_overlay(image, detections, {1: "ape", 2: "can", 5: "cat"}, OverlayConfig(score_threshold=0.5))
    drawn = [tinted(overlay, image, detections, index) for index in range(6)]
    assert drawn == [True, True, True, False, False, False]  # scores >= 0.5 only
    assert legend_rows(overlay) == [object_colour(1), object_colour(2), object_colour(5)]
    height = label_height(overlay, detections, 0)
    assert 0.02 * size[0] <= height <= 0.08 * size[0]  # labels scale with the image


def test_label_size_follows_the_image_size():
    small, large = ((240, 320), (1080, 1920))
    heights = []
    for size in (small, large):
        detections = scene_detections(*size)
        heights.append(label_height(draw_overlay(np.full((*size, 3), 100, np.uint8), detections,
                                                 config=OverlayConfig(score_threshold=0.5)), detections, 0))
    assert 3 <= heights[1] / heights[0] <= 8  # 6x the width; the small font sits at its 0.35 floor


def test_best_n_per_object_replaces_the_threshold():
    image = np.full((240, 320, 3), 100, np.uint8)
    detections = scene_detections(240, 320)
    overlay = draw_overlay(image, detections, config=OverlayConfig(top_per_object=1))
    assert [tinted(overlay, image, detections, index) for index in range(6)] == [True, True, True] + [False] * 3
    overlay = draw_overlay(image, detections, config=OverlayConfig(top_per_object=2))
    assert all(tinted(overlay, image, detections, index) for index in range(6))
    overlay = draw_overlay(image, detections, config=OverlayConfig(score_threshold=0.95))
    assert np.array_equal(overlay, image)  # nothing drawn, no legend


@pytest.mark.parametrize("scale, offset", [(1.0, 0.0), (0.3, 0.0), (0.4, 0.55)])
def test_the_default_draws_the_upper_half_of_the_score_range_whatever_the_range(scale, offset):
    """Cosine scores of one descriptor sit in 0.5-0.85, another scoring's in 0.1-0.35: the same detections."""
    image = np.full((240, 320, 3), 100, np.uint8)
    detections = scene_detections(240, 320)
    detections.scores = torch.tensor([0.9, 0.85, 0.88, 0.5, 0.2, 0.45]) * scale + offset
    overlay = draw_overlay(image, detections)
    assert [tinted(overlay, image, detections, index) for index in range(6)] == [True, True, True] + [False] * 3


def test_a_region_carries_one_label():
    """A worse detection lying mostly under a better one is not drawn; one that overlaps it a little is."""
    masks = torch.zeros(3, 120, 160, dtype=torch.bool)
    masks[0, 20:80, 20:80] = True
    masks[1, 25:85, 25:85] = True  # 0.84 of it under mask 0
    masks[2, 20:80, 70:130] = True  # 0.17 of it under mask 0
    boxes = torch.tensor([[20.0, 20, 80, 80], [25.0, 25, 85, 85], [70.0, 20, 130, 80]])
    detections = Detections(MaskRegions.from_masks(masks), boxes=boxes, obj_ids=torch.tensor([1, 2, 3]),
                            scores=torch.tensor([0.8, 0.79, 0.78]))
    assert selected(detections, EVERY).tolist() == [2, 0]  # lowest score first
    assert selected(detections, OverlayConfig(score_threshold=0.0, max_overlap=1.0)).tolist() == [2, 1, 0]
    assert selected(detections, OverlayConfig(top_per_object=1)).tolist() == [2, 0]


@pytest.mark.parametrize("options, message", [
    ({"relative_threshold": 1.5}, r"relative_threshold must be in \[0, 1\]"),
    ({"max_overlap": -0.1}, r"max_overlap must be in \[0, 1\]"),
    ({"score_threshold": 0.5, "top_per_object": 2}, "not both"),
    ({"top_per_object": 0}, "top_per_object must be >= 1"),
])
def test_bad_overlay_settings_are_refused(options, message):
    with pytest.raises(CnosError, match=message):
        OverlayConfig(**options)


def test_the_command_line_takes_a_threshold_or_a_count_not_both(capsys):
    from cnos_runtime.cli import build_parser
    from cnos_runtime.commands.common import overlay_from_args

    base = ["segment", "a.png", "--bank", "b.safetensors", "--out", "o.json", "--vis", "vis"]
    assert overlay_from_args(build_parser().parse_args(base)) == OverlayConfig()
    assert overlay_from_args(build_parser().parse_args([*base, "--vis-top", "2"])) == OverlayConfig(top_per_object=2)
    with pytest.raises(SystemExit) as stopped:
        build_parser().parse_args([*base, "--vis-threshold", "0.5", "--vis-top", "2"])
    assert stopped.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
