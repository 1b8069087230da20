"""`cnos` scoring: the semantic score alone, CNOS's matching (`scoring.matching`) of the proposals'
descriptors against the templates."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from ..config import MatchingConfig, SegmenterConfig
from ..stages import StageSpec
from .base import Scored, describe

if TYPE_CHECKING:
    import numpy as np

    from ..masks import Proposals


class CnosScorer:
    """Describes the proposals `config.proposal_chunk` at a time, then `matching.match` with `config.matching`;
    depth is not used."""

    def __init__(self, bank, descriptor, config: SegmenterConfig):
        self.bank, self.descriptor, self.config = bank, descriptor, config
        self.templates = bank.descriptors.to(descriptor.device)  # matched where the descriptors are computed

    def __call__(self, image: np.ndarray, proposals: Proposals, depth: np.ndarray | None = None,
                 K: np.ndarray | None = None) -> Scored:
        from ..descriptors.base import synchronize
        from ..preprocess import geometry_boxes
        from .matching import match

        start = time.perf_counter()
        preprocess = self.bank.preprocess_config
        query = describe(self.descriptor, image, proposals, preprocess, self.config.proposal_chunk)
        synchronize(query.device)
        described = time.perf_counter()
        nms_boxes = geometry_boxes(proposals.boxes, preprocess.geometry).to(query.device)
        result = match(query, self.templates, nms_boxes, self.config.matching)
        return Scored(proposal_index=result.proposal_index.cpu(), obj_index=result.obj_index.cpu(),
                      score=result.score.cpu().float(), formulas=None, descriptor_seconds=described - start,
                      matching_seconds=time.perf_counter() - described)


SPEC = StageSpec(name="cnos", build=CnosScorer, config=MatchingConfig)
