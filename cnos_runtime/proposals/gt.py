"""`gt` proposals: the oracle masks (`mask_visib`) of a BOP dataset, to measure the matching stage alone."""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from ..bop_io import DatasetLayout, load_scene_gt, read_mask
from ..errors import CnosError
from ..stages import StageSpec
from .base import Proposer, check_image

if TYPE_CHECKING:
    from ..masks import Proposals


class GtProposer:
    """Proposes every annotated object's visible mask of image (`scene_id`, `image_id`), each with score 1."""

    def __init__(self, layout: DatasetLayout):
        self.layout = layout
        self._scene_gt = lru_cache(maxsize=4)(lambda scene_id: load_scene_gt(layout.scene_gt_path(scene_id)))

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        """Needs `scene_id` and `image_id` in the context."""
        import torch

        from ..masks import Proposals

        check_image(image)
        if "scene_id" not in context or "image_id" not in context:
            raise CnosError("the gt proposer needs scene_id= and image_id= (the image's ids in the dataset)")
        scene_id, image_id = context["scene_id"], context["image_id"]
        scene_gt = self._scene_gt(scene_id)
        if image_id not in scene_gt:
            raise CnosError(f"{self.layout.scene_gt_path(scene_id)}: no annotations for image {image_id}")
        count = len(scene_gt[image_id])
        return Proposals.from_masks((self._mask(scene_id, image_id, gt_id, image.shape[:2]) for gt_id in range(count)),
                                    torch.ones(count), image.shape[:2])

    def _mask(self, scene_id: int, image_id: int, gt_id: int, size: tuple[int, ...]) -> np.ndarray:
        path = self.layout.mask_visib_path(scene_id, image_id, gt_id)
        mask = read_mask(path)
        if mask.shape != size:
            raise CnosError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} but the image is {size[1]}x{size[0]}")
        return mask


def build_gt_proposer(weights=None, device: str = "cpu", config: DatasetLayout | None = None) -> Proposer:
    """The oracle proposer; `config` is the dataset split's DatasetLayout (required), there are no weights."""
    if not isinstance(config, DatasetLayout):
        raise CnosError("the gt proposer needs the dataset: build_proposer('gt', config=DatasetLayout(root, split))")
    if weights is not None:
        raise CnosError(f"the gt proposer uses no weights, but got {weights}")
    return GtProposer(config)


SPEC = StageSpec(name="gt", build=build_gt_proposer, cli=False)
