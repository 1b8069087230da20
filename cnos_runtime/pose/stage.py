"""The pose stage on a Segmenter's Detections: ranks each detection's templates by descriptor similarity, poses
it (`estimate.estimate_pose`) as its labelled object and, where that pose verifies at most
`PoseConfig.relabel_up_to`, as the objects its descriptor resembles most (as many candidates as
`PoseConfig.objects` with depth, `rgb_objects` without), relabelling it where another object's pose verifies
clearly better (its score then scaled by that object's descriptor similarity relative to the label's, at most
1), and, with `PoseConfig.verify`, lets the posed model fix the masks (`masks.verified_masks`). The Detections
come back with `poses` (one PoseEstimate per detection, posing the model file the user onboarded:
`ObjectModel.source_pose`) and a `pose` stage time (new Detections: the input is left as it was)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..depth import DepthError, check_K
from ..errors import CnosError
from ..preprocess import crop_regions, proposal_image
from .config import MaskRules, PoseConfig
from .estimate import PoseEstimate, estimate_pose
from .masks import duplicates, regions_of, verified_masks
from .models import ObjectModel, load_models


def chosen_object(scores: list[float], margin: float) -> int:
    """The candidate kept: the labelled one (first) unless another's pose verifies better by more than
    `margin`, then the best-verifying one."""
    best = int(np.argmax(scores))
    return best if scores[best] > scores[0] + margin else 0


def bank_pack(bank) -> Path:
    """The template pack the bank was built from (its models and template poses); CnosError when it is gone."""
    pack = bank.metadata.get("pack_path")
    if not pack or not (Path(pack) / "pack.json").is_file():
        raise CnosError(f"{bank.path or 'the bank'}: its template pack {pack} is not there; the pose stage needs "
                        "the pack's models and template poses")
    return Path(pack)


class PoseStage:
    """Poses Detections of the bank's objects: `stage(image, detections, depth, K)`."""

    def __init__(self, bank, descriptor, models: dict[int, ObjectModel], config: PoseConfig = PoseConfig(),
                 rules: MaskRules = MaskRules()):
        self.bank, self.descriptor, self.models, self.config, self.rules = bank, descriptor, models, config, rules
        self.templates = F.normalize(bank.descriptors.float(), dim=-1)
        self.obj_index = {int(obj_id): index for index, obj_id in enumerate(bank.obj_ids)}

    @classmethod
    def for_bank(cls, bank, descriptor, config: PoseConfig = PoseConfig(), pack: str | Path | None = None):
        """The stage with the models of the bank's pack (or `pack`)."""
        return cls(bank, descriptor, load_models(pack or bank_pack(bank), bank.obj_ids), config)

    def candidates(self, image: np.ndarray, detections, count: int) -> list[list[tuple[int, np.ndarray, float]]]:
        """Each detection's `count` candidate objects as (obj_id, its template views most similar descriptor
        first, its similarity: the mean of its `top_views` best template similarities, as CNOS scores): the
        labelled object first, then the others most similar."""
        if len(detections) == 0:
            return []
        preprocess = self.bank.preprocess_config
        crops = crop_regions(proposal_image(image, preprocess.geometry), detections.regions.crops,
                             detections.regions.offsets.numpy(), preprocess)
        with torch.inference_mode():
            query = F.normalize(self.descriptor(crops).float().cpu(), dim=-1)
        similarity = torch.einsum("ovd,nd->nov", self.templates, query)  # [detections, objects, views]
        top = min(self.config.top_views, similarity.shape[-1])
        support = similarity.topk(top, dim=-1).values.mean(dim=-1)
        obj_ids = [int(obj_id) for obj_id in self.bank.obj_ids]
        found = []
        for index, obj_id in enumerate(detections.obj_ids.tolist()):
            labelled = self.obj_index[int(obj_id)]
            others = [int(i) for i in torch.argsort(support[index], descending=True).tolist() if i != labelled]
            found.append([(obj_ids[i], torch.argsort(similarity[index, i], descending=True).numpy(),
                           float(support[index, i])) for i in [labelled, *others][:count]])
        return found

    def __call__(self, image: np.ndarray, detections, depth: np.ndarray | None, K) -> object:
        if K is None:
            raise DepthError("the pose stage needs the camera intrinsics K (e.g. --camera CAM.json)")
        K = check_K(K)
        start = time.perf_counter()
        shape = (int(image.shape[0]), int(image.shape[1]))
        estimates, orders, obj_ids, factors = [], [], [], []
        count = self.config.rgb_objects if depth is None else self.config.objects
        for index, options in enumerate(self.candidates(image, detections, count)):
            crop = detections.regions.crops[index].numpy()
            offset = detections.regions.offsets[index].tolist()
            posed = [self.estimate(*options[0][:2], crop, offset, K, shape, depth)]
            if posed[0].score <= self.config.relabel_up_to:  # else the label's pose verifies well enough
                posed += [self.estimate(obj_id, order, crop, offset, K, shape, depth) for obj_id, order, _ in
                          options[1:]]
            best = chosen_object([estimate.score for estimate in posed], self.config.relabel_margin)
            estimates.append(dataclasses.replace(posed[best], seconds=sum(estimate.seconds for estimate in posed),
                                                 refine_seconds=sum(estimate.refine_seconds for estimate in posed)))
            orders.append(options[best][1])
            obj_ids.append(options[best][0])
            factors.append(min(1.0, options[best][2] / max(options[0][2], 1e-6)))
        detections = dataclasses.replace(detections, timings=dict(detections.timings))  # the input stays as it was
        if estimates:
            detections.obj_ids = torch.tensor(obj_ids, dtype=detections.obj_ids.dtype)
            detections.scores = detections.scores * torch.tensor(factors, dtype=detections.scores.dtype)
        if self.config.verify:
            detections, estimates = self._verified(detections, estimates, orders, shape, depth, K)
        detections.poses = [self.in_source_frame(estimate, obj_id)
                            for estimate, obj_id in zip(estimates, detections.obj_ids.tolist(), strict=True)]
        detections.timings["pose"] = time.perf_counter() - start
        return detections

    def estimate(self, obj_id: int, order: np.ndarray, crop: np.ndarray, offset, K: np.ndarray,
                 shape: tuple[int, int], depth: np.ndarray | None) -> PoseEstimate:
        """The pose of one mask (its crop at xyxy `offset`) as object `obj_id`, from its templates `order`
        (descriptor similarity, best first): `estimate.estimate_pose` with the stage's config."""
        return estimate_pose(self.models[int(obj_id)], order, crop, offset, K, shape, depth, self.config)

    def in_source_frame(self, estimate: PoseEstimate, obj_id) -> PoseEstimate:
        """The estimate with R, t of the source model (the file onboarded), not the pack's."""
        R, t = self.models[int(obj_id)].source_pose(estimate.R, estimate.t)
        return dataclasses.replace(estimate, R=R, t=t)

    def _verified(self, detections, estimates: list[PoseEstimate], orders, shape, depth, K):
        """Detections whose masks and scores the poses verified (split proposals add detections), best first,
        without the duplicates the fixed masks make (`masks.duplicates`)."""
        from ..segmenter import Detections

        outputs, sources = [], []
        for index, (estimate, order) in enumerate(zip(estimates, orders, strict=True)):
            obj_id = int(detections.obj_ids[index])

            def pose_again(crop, offset, obj_id=obj_id, order=order):
                return self.estimate(obj_id, order, crop, offset, K, shape, depth)

            for output in verified_masks(detections.regions.crops[index].numpy(),
                                         detections.regions.offsets[index].tolist(), estimate, pose_again,
                                         self.rules):
                outputs.append(output)
                sources.append(index)
        source = torch.tensor(sources, dtype=torch.int64)
        scores = detections.scores[source] * torch.tensor([out.factor for out in outputs], dtype=torch.float32)
        order = torch.argsort(scores, descending=True, stable=True)
        regions = regions_of([outputs[i] for i in order.tolist()], detections.regions.size)
        keep = ~duplicates(regions, detections.obj_ids[source[order]], self.rules.duplicate_iou)
        order, regions = order[keep], regions.select(keep)
        formulas = None if detections.formulas is None else [detections.formulas[i] for i in source[order].tolist()]
        verified = Detections(regions, regions.offsets.to(detections.boxes.dtype), detections.obj_ids[source[order]],
                              scores[order], dict(detections.timings), formulas)
        return verified, [outputs[i].estimate for i in order.tolist()]
