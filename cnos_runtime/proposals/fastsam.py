"""`fastsam` proposals: FastSAM-x through ultralytics (the optional extra `opencnos[fastsam]`).

Ultralytics loads `.pt` checkpoints by unpickling them (it has no weights-only path), which runs any code the
file holds: a checkpoint is loaded only when its sha256 is an official FastSAM-x/FastSAM-s release, or when
`FastSamConfig.trust_checkpoint` (`--trust-checkpoint`) says the user trusts it. The other proposers never
unpickle code.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import FastSamConfig
from ..errors import CnosError
from ..stages import Checkpoint, Option, StageSpec
from .base import Proposer, check_image

if TYPE_CHECKING:
    from ..masks import Proposals

INSTALL_HINT = "the fastsam proposer needs ultralytics: pip install 'opencnos[fastsam]'"


def import_fastsam():
    """ultralytics' FastSAM class, or a CnosError naming the extra to install.

    Importing ultralytics replaces PIL.Image.open with a wrapper that, on a file Pillow cannot identify, installs
    and imports pi-heif (offline: ModuleNotFoundError), so every unreadable image read afterwards would lose its
    one-line error; Pillow's own Image.open is put back (the runtime reads no HEIF)."""
    try:
        from ultralytics import FastSAM
        from ultralytics.utils import patches
    except ImportError as error:
        raise CnosError(f"{INSTALL_HINT} ({error})") from None
    from PIL import Image

    Image.open = getattr(patches, "_image_open", Image.open)
    return FastSAM


class FastSamProposer:
    """FastSAM with the CNOS settings; retina masks come back at the image's resolution."""

    def __init__(self, model, device: str = "cpu", config: FastSamConfig = FastSamConfig()):
        self.model, self.device, self.config = model, device, config

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        from ..masks import Proposals

        check_image(image)
        config = self.config
        result = self.model(
            np.ascontiguousarray(image[..., ::-1]),  # ultralytics reads numpy images as BGR
            device=self.device,
            retina_masks=config.retina_masks,
            imgsz=config.imgsz,
            conf=config.conf,
            iou=config.iou,
            max_det=config.max_det,
            verbose=False,
        )[0]
        if result.masks is None:
            return Proposals.empty(image.shape[:2])
        masks, scores = result.masks.data.cpu() > 0.5, result.boxes.conf.cpu().float()
        return Proposals.from_small_masks(masks, scores, image.shape[:2])


def build_fastsam_proposer(weights=None, device: str = "cpu", config: FastSamConfig | None = None) -> Proposer:
    """FastSAM-x from a path or the cache, refused unless an official release or trusted (see the module);
    a missing ultralytics is a clear error naming the extra."""
    from ..weights import check_pinned_pickle, resolve_checkpoint

    config = config or FastSamConfig()
    FastSAM = import_fastsam()
    checkpoint = check_pinned_pickle(resolve_checkpoint("fastsam_x", weights), trust=config.trust_checkpoint)
    return FastSamProposer(FastSAM(str(checkpoint)), device, config)


# Ultralytics' `.pt` releases are pickles with code: `pickled` pins their digests, GitHub's own `digest` of the
# ultralytics/assets release files (v8.2.0 and v8.4.0 hold the same bytes: 144,972,346 and 23,851,578).
_ULTRALYTICS = "https://github.com/ultralytics/assets/releases/download/v8.2.0"
SPEC = StageSpec(
    name="fastsam", build=build_fastsam_proposer, config=FastSamConfig,
    checkpoints={
        "fastsam_x": Checkpoint("FastSAM-x.pt", f"{_ULTRALYTICS}/FastSAM-x.pt",
                                "752cadc2828edb1cd4bc4f9eb587100631af06ea2108f4c9ed56df4755701e76", pickled=True),
        "fastsam_s": Checkpoint("FastSAM-s.pt", f"{_ULTRALYTICS}/FastSAM-s.pt",
                                "c9f78716a81c7aff0d608ccc73e1b82ab3aaad86005049f6a92106a0be6d0844", pickled=True),
    },
    options=(Option("--trust-checkpoint", "trust_checkpoint",
                    "load a FastSAM .pt that is not an official release (it is unpickled: it can run code)"),),
)
