"""The "cnos" geometry against the CNOS reference code itself: same masks, same network -> same detections.

golden/cnos_reference.json was computed by the reference code (nv-nguyen/cnos @bfa5a25) on the fixed input
of cnos_reference_inputs.py; golden/make_cnos_reference.py says how. The project keeps two deliberate
fixes of reference bugs, checked here too: `category_id` is the pack's obj id (the reference writes the
object's index + 1), and the box width is the mask's (the reference's is one pixel short).
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.cnos_reference_inputs import OBJ_IDS, PooledProjection, scene, templates
from helpers.full_masks import full_masks

from cnos_runtime.bank import Bank
from cnos_runtime.config import PreprocessConfig, ProposalFilterConfig
from cnos_runtime.descriptors.base import Descriptor
from cnos_runtime.preprocess import crop_templates, reference_round_trip
from cnos_runtime.proposals import Proposals
from cnos_runtime.proposals.filter import filter_proposals
from cnos_runtime.results import detection_entries
from cnos_runtime.segmenter import Segmenter

REFERENCE = json.loads((Path(__file__).parent / "golden" / "cnos_reference.json").read_text())


class PooledDescriptor(Descriptor):
    def features(self, batch):
        return self.model(batch)


def segment(geometry: str):
    config = PreprocessConfig(geometry=geometry)
    descriptor = PooledDescriptor("pooled_projection", PooledProjection(), 32, "fixed-seed13")
    rgbs, masks = templates()
    descriptors = torch.stack([descriptor(crop_templates(r, m, config)) for r, m in zip(rgbs, masks, strict=True)])
    bank = Bank(descriptors, list(OBJ_IDS),
                {"descriptor": descriptor.name, "weights_sha256": descriptor.weights_sha256, "descriptor_dim": 32,
                 "input_size": 224, "preprocess": {"geometry": geometry}})
    image, proposal_masks = scene()
    proposals = Proposals.from_masks(torch.from_numpy(proposal_masks), torch.ones(len(proposal_masks)))
    detections = Segmenter(bank, lambda _: proposals, descriptor).segment(image)
    index = [int(np.flatnonzero((proposal_masks == mask.numpy()).all(axis=(1, 2)))[0])
             for mask in full_masks(detections.regions)]
    return detections, index


def test_cnos_geometry_gives_the_reference_detections_and_scores():
    detections, index = segment("cnos")
    found = {(p, int(o)): float(s) for p, o, s in zip(index, detections.obj_ids, detections.scores, strict=True)}
    expected = {(d["proposal"], d["obj_id"]): d["score"] for d in REFERENCE["detections"]}
    assert found.keys() == expected.keys()
    for key, score in expected.items():
        assert abs(found[key] - score) < 1e-4, key


def test_exact_geometry_differs_from_the_reference():
    detections, index = segment("exact")
    scores = {(p, int(o)): float(s) for p, o, s in zip(index, detections.obj_ids, detections.scores, strict=True)}
    expected = {(d["proposal"], d["obj_id"]): d["score"] for d in REFERENCE["detections"]}
    differences = [abs(scores[key] - score) for key, score in expected.items() if key in scores]
    assert scores.keys() != expected.keys() or max(differences) > 1e-3


@pytest.mark.parametrize("geometry", ["cnos", "exact"])
def test_the_small_proposal_filter_uses_the_geometry_boxes(geometry):
    _, masks = scene()
    proposals = Proposals.from_masks(torch.from_numpy(masks), torch.arange(len(masks)).float())
    kept = filter_proposals(proposals, ProposalFilterConfig(), geometry).scores.long().tolist()
    if geometry == "cnos":
        assert kept == REFERENCE["kept_by_filter"]
    else:  # the 6 x 6 px box (0.0029 of the image) passes; the reference sees 5 x 5 (0.0020)
        assert kept == sorted(REFERENCE["kept_by_filter"] + [9])


def test_the_round_trip_changes_the_pixels_the_reference_changes():
    image, _ = scene()
    changed = reference_round_trip(image) != image
    assert int(changed.sum()) == REFERENCE["round_trip_changed_pixels"]
    assert np.all(reference_round_trip(image)[changed].astype(int) - image[changed] == -1)


def test_results_keep_the_two_fixes_of_reference_bugs():
    detections, index = segment("cnos")
    entries = detection_entries(detections, 1, 1)
    reference = {d["proposal"]: d for d in REFERENCE["detections"]}
    for entry, proposal in zip(entries, index, strict=True):
        assert entry["category_id"] == reference[proposal]["obj_id"]  # the reference writes index + 1
        x, y, width, height = reference[proposal]["reference_bbox_xywh"]
        assert entry["bbox"] == [x, y, width + 1, height + 1]  # the reference's last pixel is inclusive
    assert any(d["reference_category_id"] != d["obj_id"] for d in REFERENCE["detections"])


def restated_reference_crop(normalised: torch.Tensor, box: list[int], size: int = 224) -> torch.Tensor:
    """`CropResizePad` of the reference restated for one crop: slice the box, resize by the float32 factor
    `size / tensor` (nearest), pad only non-square crops, then resize the square by size / side."""
    x0, y0, x1, y1 = box
    crop = normalised[:, y0:y1, x0:x1]
    scale = (size / torch.tensor([max(x1 - x0, y1 - y0)]))[0].item()
    crop = torch.nn.functional.interpolate(crop[None], scale_factor=scale)[0]
    height, width = crop.shape[1:]
    if width / height != 1.0:
        top, left = max((size - height) // 2, 0), max((size - width) // 2, 0)
        crop = torch.nn.functional.pad(crop, (left, size - width - left, top, size - height - top))
    return torch.nn.functional.interpolate(crop[None], scale_factor=size / crop.shape[1])[0]


def test_cnos_crops_equal_the_restated_reference_on_200_random_boxes():
    from cnos_runtime.preprocess import crop_proposals, normalise

    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    masks = np.zeros((200, 120, 160), bool)
    for mask in masks:
        y0, x0 = rng.integers(0, 100), rng.integers(0, 140)
        mask[y0:y0 + rng.integers(2, 121 - y0), x0:x0 + rng.integers(2, 161 - x0)] = True
        mask &= rng.random(mask.shape) < 0.9  # holes
        mask[y0, x0] = True
    masks = masks[[m.any(0).sum() > 1 and m.any(1).sum() > 1 for m in masks]]
    crops = crop_proposals(image, masks)
    normalised = normalise(torch.from_numpy(image).permute(2, 0, 1).float() / 255)
    for crop, mask in zip(crops, masks, strict=True):
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        box = [cols[0], rows[0], cols[-1], rows[-1]]  # SAM's box: last pixel inclusive, read as exclusive
        expected = restated_reference_crop(normalised * torch.from_numpy(mask), box)
        assert torch.equal(crop, expected)


def test_a_proposal_one_pixel_wide_has_an_empty_cnos_crop():
    # The reference's box of a 1-pixel-wide mask has width 0 (its filter drops it); cropped anyway, it is padding.
    from cnos_runtime.preprocess import crop_proposals

    masks = np.zeros((2, 20, 20), bool)
    masks[0, 5:10, 3] = True
    masks[1, 4, 4] = True
    assert torch.all(crop_proposals(np.full((20, 20, 3), 200, np.uint8), masks) == 0)
