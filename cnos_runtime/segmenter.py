"""The CNOS pipeline on one image: proposals -> filter -> scoring (crops, descriptors, matching) -> Detections.

The scorer is the `SegmenterConfig.scoring` one (`cnos_runtime.scoring`: `cnos`, or `sam6d`, SAM-6D's scores);
depth and K, when given, go to the proposer (context keys `depth`, `K`) and to the scorer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from .config import SegmenterConfig
from .depth import DepthError, check_depth, check_depth_in_masks
from .descriptors import build_descriptor
from .masks import MaskRegions
from .preprocess import proposal_image
from .proposals import DEFAULT_PROPOSER, PROPOSERS, Proposer, build_proposer, check_image
from .proposals.filter import filter_proposals
from .scoring import SCORERS, build_scorer
from .stages import describe_config

STAGES = ("proposals", "descriptors", "matching")


@dataclass
class Detections:
    """Detected objects, best first, at the image's resolution, their masks kept cropped to their boxes
    (`regions`); timings in seconds per stage; with sam6d scoring, each detection's final-score formula."""

    regions: MaskRegions
    boxes: torch.Tensor
    obj_ids: torch.Tensor
    scores: torch.Tensor
    timings: dict[str, float] = field(default_factory=dict)
    formulas: list[str] | None = None
    poses: list | None = None  # after the pose stage: one pose.estimate.PoseEstimate per detection

    def __len__(self) -> int:
        return len(self.regions)

    @property
    def seconds(self) -> float:
        """The BOP `time`: proposal + matching stages; as in the reference, descriptors count as proposal time."""
        return float(sum(self.timings.get(stage, 0.0) for stage in STAGES))

    def best_per_object(self, count: int) -> np.ndarray:
        """Indices of the `count` highest-scored detections of each object, best first (equal scores in
        index order)."""
        order = np.argsort(-self.scores.cpu().numpy(), kind="stable")
        seen: dict[int, int] = {}
        rank = np.zeros(len(order), np.int64)
        for position, obj_id in enumerate(self.obj_ids.cpu().numpy()[order].tolist()):
            rank[position] = seen.get(obj_id, 0)
            seen[obj_id] = rank[position] + 1
        return order[rank < count]

    def select(self, indices: np.ndarray) -> Detections:
        """The detections at `indices`, in that order (timings copied)."""
        index = torch.as_tensor(np.asarray(indices, np.int64))
        chosen = index.tolist()
        return Detections(self.regions.select(index), self.boxes[index], self.obj_ids[index], self.scores[index],
                          dict(self.timings), None if self.formulas is None else [self.formulas[i] for i in chosen],
                          None if self.poses is None else [self.poses[i] for i in chosen])


class Segmenter:
    """Segments the bank's objects in RGB(-D) images: `segment(image, depth=None, K=None, **context)`.

    Proposers are called `proposer(image, **context)`; with depth the context has `depth` and `K`. A proposer
    that cannot work without them (`needs_depth`, as its spec says) gets an error when they are missing.
    `gt` needs `scene_id` and `image_id` in the context.
    """

    def __init__(self, bank, proposer: Proposer, descriptor, config: SegmenterConfig = SegmenterConfig(),
                 needs_depth: bool = False, pose=None):
        bank.check_descriptor(descriptor)
        self.bank, self.proposer, self.descriptor, self.config = bank, proposer, descriptor, config
        self.needs_depth = needs_depth
        self.pose = pose  # a pose.stage.PoseStage, or None
        self.obj_ids = torch.as_tensor(bank.obj_ids, dtype=torch.int64)
        self.preprocess = bank.preprocess_config
        self.scorer = build_scorer(config.scoring, bank, descriptor, config)

    @property
    def uses_depth(self) -> bool:
        """Whether depth changes the result: a depth proposer, or a scorer that reads it (sam6d)."""
        return self.needs_depth or SCORERS[self.config.scoring].uses_depth

    def segment(self, image: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                **context: Any) -> Detections:
        """Detections of the bank's objects (see `detect`); with a pose stage (`pose`), each with its 6D pose
        (`Detections.poses`), from depth and K or, without depth, from K alone."""
        if self.pose is None:
            return self.detect(image, depth, K, **context)
        detections = self.detect(image, depth, None if depth is None else K, **context)
        return self.pose(image, detections, None if depth is None else np.asarray(depth, np.float32), K)

    def detect(self, image: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
               **context: Any) -> Detections:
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
            check_depth_in_masks(depth, proposals.regions)
        proposed = time.perf_counter()
        scored = self.scorer(image, proposals, depth, K)
        return Detections(
            proposals.regions.select(scored.proposal_index),
            boxes=proposals.boxes[scored.proposal_index],
            obj_ids=self.obj_ids[scored.obj_index],
            scores=scored.score,
            timings={"proposals": proposed - start, "descriptors": scored.descriptor_seconds,
                     "matching": scored.matching_seconds},
            formulas=scored.formulas,
        )


@dataclass(frozen=True)
class SegmenterRecipe:
    """What `build` makes a Segmenter of, for a bank: the named proposer with its weights and config (None:
    its spec's defaults, filled in here), the SegmenterConfig, the bank's own descriptor
    (`Bank.descriptor_name`) with `descriptor_weights`, `half` (the descriptor under fp16 on CUDA / bf16 on
    CPU autocast), all on `device`. `settings()` are the JSON values of everything but the device: what a
    run's results depend on besides the bank and the images."""

    proposer: str = DEFAULT_PROPOSER
    proposer_config: Any = None
    config: SegmenterConfig = SegmenterConfig()
    proposer_weights: Any = None
    descriptor_weights: Any = None
    half: bool = False
    device: str = "cpu"

    def __post_init__(self) -> None:
        spec = PROPOSERS.get(self.proposer)
        if spec is not None and self.proposer_config is None and spec.config is not None:
            object.__setattr__(self, "proposer_config", spec.config())

    def settings(self) -> dict:
        return {item.name: describe_config(getattr(self, item.name)) for item in fields(self) if item.name != "device"}

    def build(self, bank) -> Segmenter:
        descriptor = build_descriptor(bank.descriptor_name, weights=self.descriptor_weights, device=self.device)
        descriptor.half = self.half
        proposer = build_proposer(self.proposer, weights=self.proposer_weights, device=self.device,
                                  config=self.proposer_config)
        return Segmenter(bank, proposer, descriptor, self.config, needs_depth=PROPOSERS[self.proposer].needs_depth)


def build_segmenter(bank, proposer: str = DEFAULT_PROPOSER, proposer_config: Any = None, device: str = "cpu",
                    proposer_weights: Any = None, descriptor_weights: Any = None,
                    config: SegmenterConfig = SegmenterConfig(), half: bool = False) -> Segmenter:
    """`SegmenterRecipe(...).build(bank)`: a Segmenter for `bank` with the named proposer (see SegmenterRecipe)."""
    return SegmenterRecipe(proposer, proposer_config, config, proposer_weights, descriptor_weights, half,
                           device).build(bank)
