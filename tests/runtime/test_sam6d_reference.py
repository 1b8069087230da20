"""`--scoring sam6d` against SAM-6D's own scoring code: same descriptors, masks and depth -> same scores.

golden/sam6d_reference.json was computed by SAM-6D's code (JiehongLin/SAM-6D @1c2543b,
`Instance_Segmentation_Model/`) on the fixed input of sam6d_reference_inputs.py; benchmarks/sam6d_reference.py
says how. The scorer runs here as the segmenter runs it, on a bank and a descriptor that hand it that input.
`--scoring sam6d+` (the project's choices) must differ from it where the input was made to show it.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from sam6d_reference_inputs import CROP, PATCH, PROPOSALS, scene

from cnos_runtime.bank import Bank
from cnos_runtime.config import segmenter_config
from cnos_runtime.masks import MaskRegions, Proposals
from cnos_runtime.preprocess import crop_masks
from cnos_runtime.scoring.sam6d import Sam6dScorer
from cnos_runtime.scoring.scores import patch_coverage

GOLDEN = json.loads((Path(__file__).parent / "golden" / "sam6d_reference.json").read_text())
TOLERANCE = 1e-4


class GivenDescriptor:
    """Hands the scorer the input's descriptors and patch tokens (unit rows), whatever the crops."""

    device, patch_size = torch.device("cpu"), PATCH

    def __init__(self, cls, tokens):
        self.cls, self.tokens = F.normalize(cls, dim=-1), F.normalize(tokens, dim=-1)

    def with_patches(self, crops):
        assert len(crops) == len(self.cls)
        return self.cls, self.tokens


@pytest.fixture(scope="module")
def inputs():
    return scene()


def scorer(inputs, scoring):
    templates = inputs["template_masks"]
    coverage = patch_coverage(templates.flatten(0, 1), PATCH).reshape(*templates.shape[:2], -1)
    bank = Bank(descriptors=F.normalize(inputs["template_cls"], dim=-1), obj_ids=[1, 2],
                metadata={"version": 2, "descriptor": "given", "preprocess": {"size": CROP, "geometry": "cnos"}},
                rotations=inputs["rotations"][None].expand(2, -1, -1, -1), model_points=inputs["points"],
                patch_coverage=coverage, patches=F.normalize(inputs["template_tokens"], dim=-1))
    return Sam6dScorer(bank, GivenDescriptor(inputs["cls"], inputs["tokens"]), segmenter_config(scoring))


def run(inputs, scoring):
    proposals = Proposals(MaskRegions.from_masks(inputs["masks"]), inputs["boxes"], torch.ones(len(PROPOSALS)))
    image = np.zeros((*inputs["depth"].shape, 3), np.uint8)
    return scorer(inputs, scoring)(image, proposals, inputs["depth"].numpy(), inputs["K"].numpy())


def test_the_crops_are_the_masks_sam6d_was_given(inputs):
    crops = crop_masks(inputs["masks"].numpy(), CROP, "cnos", proposals=True)
    assert torch.equal(crops, inputs["crop_masks"])
    coverage = patch_coverage(inputs["crop_masks"], PATCH)
    assert (coverage == 0.5).sum() >= 10  # patches exactly half covered: valid for sam6d+ only


def test_scores_equal_sam6d_own_code(inputs):
    """The same detections (SAM-6D lists them object by object, the project best first) with the same scores."""
    result = run(inputs, "sam6d")
    assert sorted(result.proposal_index.tolist()) == sorted(GOLDEN["kept_after_nms"])
    assert result.score.tolist() == sorted(result.score.tolist(), reverse=True)
    order = [GOLDEN["selected"].index(i) for i in result.proposal_index.tolist()]
    for name, values in (("semantic", result.semantic), ("appearance", result.appearance),
                         ("visible", result.visible), ("geometric", result.geometric), ("final", result.score)):
        assert values.tolist() == pytest.approx([GOLDEN[name][k] for k in order], abs=TOLERANCE), name
    assert result.obj_index.tolist() == [GOLDEN["obj_index"][k] for k in order]
    assert result.view_index.tolist() == [GOLDEN["best_template"][k] for k in order]


def test_sam6d_plus_differs_where_the_project_chose_otherwise(inputs):
    exact, plus = run(inputs, "sam6d"), run(inputs, "sam6d+")
    # NMS on the inclusive boxes keeps both proposals 34 px apart (IoU 0.244 < 0.25), in both scorings.
    assert {0, 1} <= set(plus.proposal_index.tolist()) and {0, 1} <= set(exact.proposal_index.tolist())
    common = sorted(set(exact.proposal_index.tolist()) & set(plus.proposal_index.tolist()))
    pick = {name: [r.proposal_index.tolist().index(i) for i in common] for name, r in (("e", exact), ("p", plus))}
    assert torch.equal(exact.semantic[pick["e"]], plus.semantic[pick["p"]])
    for name in ("appearance", "visible", "geometric"):
        difference = (getattr(exact, name)[pick["e"]] - getattr(plus, name)[pick["p"]]).abs().max()
        assert difference > 0.01, name
