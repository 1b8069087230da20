"""What every proposer is (the `Proposer` protocol) and the image helpers they share."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..errors import CnosError

if TYPE_CHECKING:
    from ..masks import Proposals


class Proposer(Protocol):
    """`proposer(image uint8 HxWx3, **context) -> Proposals`, masks at the image's resolution. The context may
    hold `depth` (float32 HxW, mm, 0 = missing) and `K` (3x3), or `scene_id` and `image_id`: a proposer
    takes what it uses and ignores the rest."""

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals: ...


def resize_to_width(image: np.ndarray, width: int) -> np.ndarray:
    """The image scaled (aspect kept) to `width` pixels wide, as the reference does before SAM."""
    import cv2

    height = max(1, round(image.shape[0] * width / image.shape[1]))
    if image.shape[1] == width:
        return image
    interpolation = cv2.INTER_AREA if width < image.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


def check_image(image: np.ndarray) -> None:
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        described = getattr(image, "shape", type(image).__name__)
        raise CnosError(f"a proposer needs a uint8 HxWx3 RGB image, got {described}")
