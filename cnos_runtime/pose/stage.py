"""The pose stage on a Segmenter's Detections: ranks each detection's templates by descriptor similarity, poses
it (`estimate.estimate_pose`) and, with `PoseConfig.verify`, lets the posed model fix the masks
(`masks.verified_masks`). The Detections come back with `poses` (one PoseEstimate per detection, posing the
model file the user onboarded: `ObjectModel.source_pose`) and a `pose` stage time."""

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

    def view_orders(self, image: np.ndarray, detections) -> list[np.ndarray]:
        """Each detection's template views, most similar descriptor first."""
        if len(detections) == 0:
            return []
        preprocess = self.bank.preprocess_config
        crops = crop_regions(proposal_image(image, preprocess.geometry), detections.regions.crops,
                             detections.regions.offsets.numpy(), preprocess)
        with torch.inference_mode():
            query = F.normalize(self.descriptor(crops).float().cpu(), dim=-1)
        orders = []
        for row, obj_id in zip(query, detections.obj_ids.tolist(), strict=True):
            similarity = self.templates[self.obj_index[int(obj_id)]] @ row
            orders.append(torch.argsort(similarity, descending=True).numpy())
        return orders

    def __call__(self, image: np.ndarray, detections, depth: np.ndarray | None, K) -> object:
        if K is None:
            raise DepthError("the pose stage needs the camera intrinsics K (e.g. --camera CAM.json)")
        K = check_K(K)
        start = time.perf_counter()
        shape = (int(image.shape[0]), int(image.shape[1]))
        orders = self.view_orders(image, detections)
        estimates = []
        for index, order in enumerate(orders):
            model = self.models[int(detections.obj_ids[index])]
            crop = detections.regions.crops[index].numpy()
            estimates.append(estimate_pose(model, order, crop, detections.regions.offsets[index].tolist(), K,
                                           shape, depth, self.config))
        if self.config.verify:
            detections, estimates = self._verified(detections, estimates, orders, shape, depth, K)
        detections.poses = [self.in_source_frame(estimate, obj_id)
                            for estimate, obj_id in zip(estimates, detections.obj_ids.tolist(), strict=True)]
        detections.timings["pose"] = time.perf_counter() - start
        return detections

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
            model = self.models[int(detections.obj_ids[index])]

            def pose_again(crop, offset, model=model, order=order):
                return estimate_pose(model, order, crop, offset, K, shape, depth, self.config)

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
