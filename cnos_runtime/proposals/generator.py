"""The proposer around a segment-anything style automatic mask generator (SAM's and SAM 2's)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import MaskGeneratorConfig
from .base import check_image, resize_to_width

if TYPE_CHECKING:
    from ..masks import Proposals


class GeneratorProposer:
    """Runs `generator.generate` (records with a binary `segmentation` and a `predicted_iou`) on the image
    resized to `config.input_width`; the masks are upsampled to the image region by region. The proposer
    score is the predicted IoU."""

    def __init__(self, generator: Any, config: MaskGeneratorConfig):
        self.generator, self.config = generator, config

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        import torch

        from ..masks import Proposals

        check_image(image)
        small = resize_to_width(image, self.config.input_width)
        with torch.inference_mode():
            records = self.generator.generate(small)
        if not records:
            return Proposals.empty(image.shape[:2])
        masks = torch.from_numpy(np.stack([record["segmentation"] for record in records]))
        scores = torch.tensor([record["predicted_iou"] for record in records], dtype=torch.float32)
        return Proposals.from_small_masks(masks, scores, image.shape[:2])
