"""The CNOS pipeline on one image: proposals -> filter -> crops -> descriptors -> matching -> Detections.

With `SegmenterConfig(scoring="sam6d")` the matching stage scores as SAM-6D (`scoring.sam6d`); depth and K,
when given, go to the proposer (context keys `depth`, `K`) and to SAM-6D's geometric score.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from .config import SegmenterConfig
from .depth import DepthError, check_depth, check_depth_in_masks
from .descriptors import build_descriptor
from .descriptors.base import synchronize
from .matching import match
from .preprocess import crop_regions, geometry_boxes, proposal_image
from .proposals import DEFAULT_PROPOSER, Proposals, build_proposer, check_image
from .proposals.base import MaskRegions
from .proposals.filter import filter_proposals
from .scoring.sam6d import Sam6dScorer

STAGES = ("proposals", "descriptors", "matching")


class Detections:
    """Detected objects, best first, at the image's resolution; timings in seconds per stage.

    The masks are kept cropped to their boxes (`regions`, as Proposals keep them); `masks` expands them to
    bool [D, H, W] (D x H x W bytes, the expensive path kept for old callers). `Detections(masks, ...)` takes
    full-size masks, `from_regions` cropped ones. After the pose stage, `poses` holds one
    `pose.estimate.PoseEstimate` (R, t mm, score, seconds) per detection; else it is None.
    """

    poses = None

    def __init__(self, masks: torch.Tensor, boxes: torch.Tensor, obj_ids: torch.Tensor, scores: torch.Tensor,
                 timings: dict[str, float] | None = None, formulas: list[str] | None = None):
        self.regions = MaskRegions.from_masks(masks)
        self.boxes, self.obj_ids, self.scores, self.timings = boxes, obj_ids, scores, dict(timings or {})
        self.formulas = formulas  # sam6d scoring: each detection's final-score formula

    @classmethod
    def from_regions(cls, regions: MaskRegions, boxes: torch.Tensor, obj_ids: torch.Tensor, scores: torch.Tensor,
                     timings: dict[str, float] | None = None, formulas: list[str] | None = None) -> Detections:
        detections = cls.__new__(cls)
        detections.regions, detections.boxes, detections.obj_ids = regions, boxes, obj_ids
        detections.scores, detections.timings, detections.formulas = scores, dict(timings or {}), formulas
        return detections

    def __len__(self) -> int:
        return len(self.regions)

    @property
    def masks(self) -> torch.Tensor:
        """Full-size bool masks [D, H, W] (expensive); results and overlays expand one mask at a time."""
        return self.regions.all_full()

    @property
    def seconds(self) -> float:
        """The BOP `time`: proposal + matching stages; as in the reference, descriptors count as proposal time."""
        return float(sum(self.timings.get(stage, 0.0) for stage in STAGES))


class Segmenter:
    """Segments the bank's objects in RGB(-D) images: `segment(image, depth=None, K=None, **context)`.

    Proposers are called `proposer(image, **context)`; with depth the context has `depth` and `K` (a
    proposer that does not use them ignores them; one whose class sets `needs_depth = True` gets an error
    when they are missing). `gt` needs `scene_id` and `image_id` in the context.
    """

    def __init__(self, bank, proposer: Callable[..., Proposals], descriptor,
                 config: SegmenterConfig = SegmenterConfig(), pose=None):
        bank.check_descriptor(descriptor)
        self.bank, self.proposer, self.descriptor, self.config = bank, proposer, descriptor, config
        self.pose = pose  # a pose.stage.PoseStage, or None
        self.obj_ids = torch.as_tensor(bank.obj_ids, dtype=torch.int64)
        self.preprocess = bank.preprocess_config
        self.templates = bank.descriptors.to(descriptor.device)  # matched where the descriptors are computed
        self.sam6d = Sam6dScorer(bank, descriptor, config) if config.scoring == "sam6d" else None

    @property
    def needs_depth(self) -> bool:
        """Whether the proposer cannot work without depth and K."""
        return bool(getattr(self.proposer, "needs_depth", False))

    @property
    def uses_depth(self) -> bool:
        """Whether depth changes the result: a depth proposer, or sam6d's geometric score."""
        return self.needs_depth or self.sam6d is not None

    def describe(self, image: np.ndarray, regions: MaskRegions) -> torch.Tensor:
        """Descriptors [N, C] of the proposals' crops, computed `proposal_chunk` masks at a time."""
        step = self.config.proposal_chunk
        chunks = [
            self.descriptor(crop_regions(image, regions.crops[start:start + step],
                                         regions.offsets[start:start + step].numpy(), self.preprocess))
            for start in range(0, len(regions), step)
        ]
        return torch.cat(chunks) if chunks else torch.zeros((0, self.descriptor.dim))

    def segment(self, image: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                **context) -> Detections:
        """Detections of the bank's objects (see `detect`); with a pose stage (`pose`), each with its 6D pose
        (`Detections.poses`), from depth and K or, without depth, from K alone."""
        if self.pose is None:
            return self.detect(image, depth, K, **context)
        detections = self.detect(image, depth, None if depth is None else K, **context)
        return self.pose(image, detections, None if depth is None else np.asarray(depth, np.float32), K)

    def detect(self, image: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
               **context) -> Detections:
        """Detections of the bank's objects in an RGB uint8 HxWx3 image (empty when nothing is proposed).

        depth: float32 HxW in mm (0 = missing) aligned with the image; K: its 3x3 intrinsics. Bad depth or K
        raise DepthError (a CnosError) before anything is computed.
        """
        check_image(image)
        if depth is not None or K is not None:
            depth, K = check_depth(image.shape, depth, K)
            context.update(depth=depth, K=K)
        elif self.needs_depth:
            raise DepthError(f"the {type(self.proposer).__name__} proposer needs depth and K; none were given")
        start = time.perf_counter()
        geometry = self.preprocess.geometry
        image = proposal_image(image, geometry)
        proposals = filter_proposals(self.proposer(image, **context), self.config.proposal_filter, geometry)
        if depth is not None:
            check_depth_in_masks(depth, proposals.masks)
        proposed = time.perf_counter()
        if self.sam6d is not None:
            return self._sam6d_detections(image, proposals, depth, K, proposed - start)
        query = self.describe(image, proposals.regions)
        synchronize(query.device)
        described = time.perf_counter()
        nms_boxes = geometry_boxes(proposals.boxes, geometry).to(query.device)
        result = match(query, self.templates, nms_boxes, self.config.matching)
        kept = result.proposal_index.cpu()
        matched = time.perf_counter()
        return Detections.from_regions(
            proposals.regions.select(kept),
            boxes=proposals.boxes[kept],
            obj_ids=self.obj_ids[result.obj_index.cpu()],
            scores=result.score.cpu().float(),
            timings={"proposals": proposed - start, "descriptors": described - proposed,
                     "matching": matched - described},
        )

    def _sam6d_detections(self, image, proposals: Proposals, depth, K, proposal_seconds: float) -> Detections:
        result = self.sam6d(image, proposals, depth, K)
        return Detections.from_regions(
            proposals.regions.select(result.proposal_index),
            boxes=proposals.boxes[result.proposal_index],
            obj_ids=self.obj_ids[result.obj_index],
            scores=result.score,
            timings={"proposals": proposal_seconds, "descriptors": result.descriptor_seconds,
                     "matching": result.matching_seconds},
            formulas=result.formulas,
        )


def build_segmenter(bank, proposer: str = DEFAULT_PROPOSER, proposer_config: Any = None, device: str = "cpu",
                    proposer_weights: Any = None, descriptor_weights: Any = None,
                    config: SegmenterConfig = SegmenterConfig(), half: bool = False) -> Segmenter:
    """A Segmenter for `bank`: the bank's own descriptor (`Bank.descriptor_name`) with `descriptor_weights`, and
    the named proposer with its weights and config (None = defaults), both on `device`; `half` runs the
    descriptor under fp16 (CUDA) / bf16 (CPU) autocast."""
    descriptor = build_descriptor(bank.descriptor_name, weights=descriptor_weights, device=device)
    descriptor.half = half
    proposer_fn = build_proposer(proposer, weights=proposer_weights, device=device, config=proposer_config)
    return Segmenter(bank, proposer=proposer_fn, descriptor=descriptor, config=config)

