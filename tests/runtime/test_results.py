"""BOP results: column-major uncompressed RLE checked with pycocotools, bbox from the mask, atomic writes."""

import json

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from pycocotools import mask as mask_utils

from cnos_runtime.errors import CnosError
from cnos_runtime.masks import MaskRegions
from cnos_runtime.results import (
    detection_entries,
    mask_to_bbox,
    mask_to_rle,
    results_filename,
    write_results_atomic,
)
from cnos_runtime.segmenter import Detections


def decode(rle):
    height, width = rle["size"]
    return mask_utils.decode(mask_utils.frPyObjects(rle, height, width)).astype(bool)


def test_rle_is_column_major_and_starts_with_zeros():
    mask = np.array([[1, 0, 0], [1, 1, 0]], bool)
    # column by column: (1, 1), (0, 1), (0, 0) -> 0 zeros, 2 ones, 1 zero, 1 one, 2 zeros
    assert mask_to_rle(mask) == {"counts": [0, 2, 1, 1, 2], "size": [2, 3]}


@pytest.mark.parametrize("seed", range(3))
def test_rle_round_trips_through_pycocotools(seed):
    mask = np.random.default_rng(seed).random((37, 53)) > 0.6
    rle = mask_to_rle(mask)
    assert np.array_equal(decode(rle), mask)
    assert mask_to_bbox(mask) == mask_utils.toBbox(mask_utils.frPyObjects(rle, 37, 53)).tolist()


def test_empty_and_full_masks_round_trip():
    for mask in (np.zeros((4, 5), bool), np.ones((4, 5), bool)):
        assert np.array_equal(decode(mask_to_rle(mask)), mask)
    assert mask_to_bbox(np.zeros((4, 5), bool)) == [0, 0, 0, 0]


def test_bbox_is_xywh_of_the_mask():
    mask = np.zeros((20, 30), bool)
    mask[5:9, 10:21] = True
    assert mask_to_bbox(mask) == [10, 5, 11, 4]


def detections(height=20, width=30):
    masks = torch.zeros(2, height, width, dtype=torch.bool)
    masks[0, 5:9, 10:21] = True
    masks[1, 0:3, 0:2] = True
    return Detections(MaskRegions.from_masks(masks), boxes=torch.tensor([[10.0, 5, 21, 9], [0.0, 0, 2, 3]]),
                      obj_ids=torch.tensor([7, 2]), scores=torch.tensor([0.9, 0.4]),
                      timings={"proposals": 0.5, "descriptors": 0.25, "matching": 0.125})


def test_entries_carry_ids_score_bbox_segmentation_and_one_time_per_image():
    entries = detection_entries(detections(), scene_id=48, image_id=3)
    assert [entry["category_id"] for entry in entries] == [7, 2]
    assert [entry["score"] for entry in entries] == pytest.approx([0.9, 0.4])
    assert {entry["time"] for entry in entries} == {0.875}
    assert all(entry["scene_id"] == 48 and entry["image_id"] == 3 for entry in entries)
    assert entries[1]["bbox"] == [0, 0, 2, 3]
    assert np.array_equal(decode(entries[0]["segmentation"]), full_masks(detections().regions)[0].numpy())
    json.dumps(entries)  # plain JSON types only


def test_write_is_atomic(tmp_path):
    path = tmp_path / "out" / results_filename("cnos-classical", "lmo", "test")
    assert path.name == "cnos-classical_lmo-test.json"
    write_results_atomic(path, detection_entries(detections(), 1, 1))
    assert len(json.loads(path.read_text())) == 2
    with pytest.raises(TypeError):
        write_results_atomic(path, [{"score": object()}])
    assert len(json.loads(path.read_text())) == 2  # the previous results survive a failed write
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left


def test_method_name_with_underscore_is_refused():
    with pytest.raises(CnosError, match="without '_'"):
        results_filename("cnos_sam", "lmo", "test")
    with pytest.raises(CnosError, match="without '_' or '.'"):
        results_filename("cnos.v2", "lmo", "test")


def parse_result_filename(name: str) -> tuple[str, str, str, str | None]:
    """bop_toolkit's reading of a results file name (inout.parse_result_filename), restated."""
    method, dataset_info = name.split(".")[0].split("_")[:2]
    parts = dataset_info.split("-")
    return method, parts[0], parts[1], parts[2] if len(parts) > 2 else None


@pytest.mark.parametrize("dataset, split, expected", [
    ("lmo", "test", ("lmo", "test", None)),
    ("cnos_onboarding_pbr", "test", ("cnosonboardingpbr", "test", None)),
    ("my-data.v2", "train_pbr", ("mydatav2", "train", "pbr")),
])
def test_names_read_back_as_bop_toolkit_parses_them(dataset, split, expected):
    name = results_filename("cnos-sam", dataset, split)
    assert parse_result_filename(name) == ("cnos-sam", *expected)


def test_unrepresentable_split_and_dataset_names_are_refused():
    with pytest.raises(CnosError, match="not a BOP split name"):
        results_filename("cnos", "lmo", "train_pbr_extra")
    with pytest.raises(CnosError, match="no letter or digit"):
        results_filename("cnos", "__", "test")
