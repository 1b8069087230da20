"""SAM-6D scoring of one image's proposals: semantic, appearance, visible ratio, geometric, final.

The flow of SAM-6D's `Instance_Segmentation_Model/model/detector.py` (`test_step`): the semantic score with
its threshold, the best template of the predicted object, the appearance score and visible ratio against
that template's patches (`compute_appearance_score`, `compute_geometric_score`), the geometric score from
depth (`project_template_to_image`), the final score, then per-object NMS on SAM's last-pixel-inclusive boxes
(`Detections.apply_nms_per_object_id`; with `exact=False` the boxes of the bank's geometry, as the `cnos`
scoring's NMS). `Sam6dConfig.exact` picks SAM-6D's numbers or the project's choices (scores.py says which
differ). Proposals are described
`proposal_chunk` at a time and their patch descriptors are dropped once scored, so memory stays bounded;
only the chosen templates' patches are read from the bank.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..config import Sam6dConfig, SegmenterConfig
from ..stages import StageSpec
from .base import Scored

if TYPE_CHECKING:
    import torch

    from ..masks import MaskRegions, Proposals


@dataclass
class Sam6dResult(Scored):
    """Kept proposals, best first, with every score (`score` is the final one); `formulas[i]` is the
    final-score formula of detection i."""

    semantic: torch.Tensor
    appearance: torch.Tensor
    visible: torch.Tensor
    geometric: torch.Tensor  # 0 where there was no depth
    view_index: torch.Tensor  # int64 [D], the best template


class Sam6dScorer:
    """Scores proposals against a version 2 bank (patch descriptors, rotations, model points)."""

    def __init__(self, bank, descriptor, config: SegmenterConfig):
        import torch.nn.functional as F

        from .scores import valid_patches

        bank.check_sam6d(str(bank.path) if bank.path is not None else "the bank")
        self.bank, self.descriptor, self.config = bank, descriptor, config
        self.templates = F.normalize(bank.descriptors.float(), dim=-1).to(descriptor.device)
        self.exact = config.sam6d.exact
        self.template_valid = valid_patches(bank.patch_coverage.float(), config.sam6d.patch_coverage,
                                            self.exact)  # [O, V, P]

    def _chunk(self, image: np.ndarray, regions: MaskRegions, preprocess):
        """One chunk's selected proposals (local index), objects, best views, semantic, appearance, visible."""
        import torch

        from ..descriptors.base import synchronize
        from ..preprocess import crop_regions_and_masks
        from .matching import object_scores
        from .scores import appearance_scores, patch_coverage, valid_patches, visible_ratios

        config, device = self.config, self.descriptor.device
        start = time.perf_counter()
        crops, crop_masks = crop_regions_and_masks(image, regions.crops, regions.offsets.numpy(), preprocess)
        descriptors, patches = self.descriptor.with_patches(crops)
        synchronize(device)
        described = time.perf_counter()
        semantic, obj_index = object_scores(descriptors, self.templates, config.matching.aggregation,
                                            config.matching.top_k).max(dim=-1)
        selected = torch.nonzero(semantic > config.sam6d.semantic_threshold).flatten()
        obj_index = obj_index[selected]
        per_view = torch.einsum("nc,nvc->nv", descriptors[selected], self.templates[obj_index])
        view_index = per_view.argmax(dim=1)
        query_masks = crop_masks[selected.cpu()]
        query_valid = valid_patches(patch_coverage(query_masks, self.descriptor.patch_size).to(device),
                                    config.sam6d.patch_coverage, self.exact)
        template = self.bank.read_patches(obj_index, view_index).to(device)
        template_valid = self.template_valid[obj_index.cpu(), view_index.cpu()].to(device)
        query = patches[selected]
        appearance = appearance_scores(query, query_valid, template, template_valid, self.exact)
        visible = visible_ratios(query, query_valid, template, template_valid, config.sam6d.visible_threshold,
                                 self.exact)
        synchronize(device)
        return ([selected.cpu(), obj_index.cpu(), view_index.cpu(), semantic[selected].cpu(), appearance.cpu(),
                 visible.cpu()], described - start, time.perf_counter() - described)

    def __call__(self, image: np.ndarray, proposals: Proposals, depth: np.ndarray | None = None,
                 K: np.ndarray | None = None) -> Sam6dResult:
        import torch

        from ..preprocess import geometry_boxes
        from .matching import best_per_object
        from .scores import (
            FORMULA_RGB,
            FORMULA_RGBD,
            final_scores,
            geometric_scores,
            inclusive_boxes,
            sam6d_geometric_scores,
        )

        preprocess, step = self.bank.preprocess_config, self.config.proposal_chunk
        columns: list[list[torch.Tensor]] = [[] for _ in range(6)]
        describing, matching = 0.0, 0.0
        with torch.inference_mode():
            for offset in range(0, len(proposals), step):
                chunk = proposals.regions.select(torch.arange(offset, min(offset + step, len(proposals))))
                values, described, matched = self._chunk(image, chunk, preprocess)
                values[0] = values[0] + offset
                for column, value in zip(columns, values, strict=True):
                    column.append(value)
                describing, matching = describing + described, matching + matched
            start = time.perf_counter()
            empty = [torch.zeros(0, dtype=torch.int64)] * 3 + [torch.zeros(0)] * 3
            selected, obj_index, view_index, semantic, appearance, visible = (
                torch.cat(column) if column else blank for column, blank in zip(columns, empty, strict=True))
            geometric = torch.zeros_like(semantic)
            has_depth = torch.zeros(len(semantic), dtype=torch.bool)
            if depth is not None and len(selected):
                geometric, has_depth = (sam6d_geometric_scores if self.exact else geometric_scores)(
                    self.bank.model_points[obj_index], self.bank.rotations[obj_index, view_index],
                    proposals.regions.select(selected), proposals.boxes[selected], torch.from_numpy(depth),
                    torch.from_numpy(np.asarray(K, dtype=np.float64)))
            score = torch.where(has_depth, final_scores(semantic, appearance, geometric, visible),
                                final_scores(semantic, appearance))
            boxes = proposals.boxes[selected]
            nms_boxes = inclusive_boxes(boxes) if self.exact else geometry_boxes(boxes, preprocess.geometry)
            kept = best_per_object(torch.arange(len(selected)), score, obj_index, nms_boxes, self.config.matching)
            matching += time.perf_counter() - start
        return Sam6dResult(
            proposal_index=selected[kept], obj_index=obj_index[kept], score=score[kept].float(),
            formulas=[FORMULA_RGBD if flag else FORMULA_RGB for flag in has_depth[kept].tolist()],
            descriptor_seconds=describing, matching_seconds=matching,
            semantic=semantic[kept], appearance=appearance[kept], visible=visible[kept],
            geometric=geometric[kept], view_index=view_index[kept])


# sam6d: SAM-6D's numbers (Sam6dConfig.exact); sam6d+: the same scores with the project's choices
SPECS = (StageSpec(name="sam6d", build=Sam6dScorer, config=Sam6dConfig, uses_depth=True),
         StageSpec(name="sam6d+", build=Sam6dScorer, config=Sam6dConfig, uses_depth=True))
