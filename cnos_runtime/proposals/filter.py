"""The reference proposal filter: drop proposals too small to be objects."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..config import ProposalFilterConfig

if TYPE_CHECKING:
    from ..masks import Proposals


def filter_proposals(proposals: Proposals, config: ProposalFilterConfig = ProposalFilterConfig(),
                     geometry: str = "cnos") -> Proposals:
    """Keep proposals whose box area > side_fraction^2 and mask area > area_fraction of the image (as CNOS).

    The box is the geometry's (see `geometry_boxes`): under "cnos" the reference's, one pixel narrower and
    shorter, with the reference's float32 arithmetic."""
    from ..preprocess import geometry_boxes

    if len(proposals) == 0:
        return proposals
    image_area = proposals.size[0] * proposals.size[1]
    boxes = geometry_boxes(proposals.boxes, geometry).float()
    box_fraction = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) / image_area
    mask_fraction = proposals.regions.areas() / image_area
    keep = (box_fraction > config.min_box_side_fraction**2) & (mask_fraction > config.min_mask_area_fraction)
    return proposals.select(keep)
