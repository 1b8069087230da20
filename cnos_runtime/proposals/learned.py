"""`learned` proposals: a class-agnostic instance segmenter trained by this project on its own PBR renders.

The network (`learned_net.ProposerNet`, EfficientNet-Lite0 + a light decoder) predicts per pixel whether it
belongs to an object and its normalised distance to the object's border (1 at the centre). Instances are cut
deep-watershed style: at each interior level, the connected components above it seed a watershed of the
distance map inside the foreground; every region at every level is a candidate (a hierarchy, as SAM's
automatic generator gives several granularities), de-duplicated by mask IoU. A candidate's score is its mean
foreground probability times its peak interior distance. The weights ship with the package
(`proposals/weights/`, sha256 in `weights.SHIPPED`); nothing is downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CnosError
from ..stages import StageSpec
from .base import Proposer, check_image, resize_to_width

if TYPE_CHECKING:
    from ..masks import Proposals
    from .learned_net import ProposerNet

WEIGHTS_DIR = Path(__file__).with_name("weights")
WEIGHTS_FILE = WEIGHTS_DIR / "proposer_lite0.safetensors"
MULTIPLE = 32  # the network's total stride: inputs are padded to a multiple of it


@dataclass(frozen=True)
class LearnedConfig:
    """The learned proposer's decoding.

    input_width: the image is resized to this width first (the training renders' scale matches 640 px).
    foreground: probability above which a pixel belongs to some object.
    levels: interior-distance thresholds whose components seed one watershed each.
    min_area_fraction / max_area_fraction: candidates outside these fractions of the image are dropped.
    dedupe_iou: a candidate whose mask IoU with a better one reaches this is dropped.
    threads: torch CPU threads for the network (1 is fastest on a loaded machine).
    """

    input_width: int = 640
    foreground: float = 0.5
    levels: tuple[float, ...] = (0.1, 0.25, 0.4, 0.55, 0.7)
    min_area_fraction: float = 4e-4
    max_area_fraction: float = 0.5
    max_proposals: int = 200
    dedupe_iou: float = 0.85
    threads: int = 1


def load_proposer_net(weights: str | Path | None = None) -> tuple[ProposerNet, str]:
    """The network with the shipped weights (sha256 checked against `weights.SHIPPED`) or those of a
    safetensors file; (the network in eval mode, the file's sha256)."""
    from ..weights import SHIPPED, load_state_dict_safely, sha256_file
    from .learned_net import ProposerNet

    path = Path(weights) if weights is not None else WEIGHTS_FILE
    if not path.is_file():
        raise CnosError(f"{path}: learned proposer weights not found")
    digest = sha256_file(path)
    if weights is None and digest != SHIPPED[path.name]:
        raise CnosError(f"{path}: sha256 {digest} is not the shipped weights' {SHIPPED[path.name]}; "
                        "reinstall the package")
    state = load_state_dict_safely(path)
    net = ProposerNet()
    try:
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()}, strict=True)
    except RuntimeError as error:
        raise CnosError(f"{path}: weights do not fit the learned proposer: "
                        f"{' '.join(str(error).split())[:300]}") from None
    return net.eval(), digest


def predict(net: ProposerNet, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Foreground and interior-distance probabilities [h, w] at half the image's resolution (uint8 RGB in)."""
    import torch
    import torch.nn.functional as F

    height, width = image.shape[:2]
    device = next(net.parameters()).device
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None].float() / 255.0
    pad_h, pad_w = -height % MULTIPLE, -width % MULTIPLE
    x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
    with torch.inference_mode():
        logits = net(x)
        logits = F.interpolate(logits, scale_factor=2, mode="bilinear", align_corners=False)
    probabilities = torch.sigmoid(logits[0, :, :(height + 1) // 2, :(width + 1) // 2]).cpu().numpy()
    return probabilities[0], probabilities[1]


def decode(foreground: np.ndarray, interior: np.ndarray, config: LearnedConfig) -> tuple[list[np.ndarray], list[float]]:
    """Candidate masks (bool, the maps' size) and scores from the two probability maps, best first."""
    from scipy import ndimage
    from skimage.segmentation import watershed

    inside = foreground > config.foreground
    area = foreground.size
    min_area, max_area = config.min_area_fraction * area, config.max_area_fraction * area
    candidates: list[tuple[float, np.ndarray]] = []
    for level in (0.0, *config.levels):
        markers, count = ndimage.label(inside & (interior > level))
        if count == 0:
            continue
        regions = markers if level == 0.0 else watershed(-interior, markers, mask=inside)
        slices = ndimage.find_objects(regions)
        for label, region_slice in enumerate(slices, start=1):
            if region_slice is None:
                continue
            crop = regions[region_slice] == label
            pixels = int(crop.sum())
            if not min_area <= pixels <= max_area:
                continue
            mask = np.zeros_like(inside)
            mask[region_slice] = crop
            score = float(foreground[mask].mean() * interior[mask].max())
            candidates.append((score, mask))
    candidates.sort(key=lambda item: -item[0])
    kept_masks: list[np.ndarray] = []
    kept_scores: list[float] = []
    kept_boxes: list[tuple[int, int, int, int]] = []
    for score, mask in candidates:
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        if any(_mask_iou(mask, box, other, other_box) >= config.dedupe_iou
               for other, other_box in zip(kept_masks, kept_boxes, strict=True)):
            continue
        kept_masks.append(mask)
        kept_scores.append(score)
        kept_boxes.append(box)
        if len(kept_masks) == config.max_proposals:
            break
    return kept_masks, kept_scores


def _mask_iou(a: np.ndarray, box_a, b: np.ndarray, box_b) -> float:
    y1, y2 = max(box_a[0], box_b[0]), min(box_a[1], box_b[1])
    x1, x2 = max(box_a[2], box_b[2]), min(box_a[3], box_b[3])
    if y1 >= y2 or x1 >= x2:
        return 0.0
    intersection = int((a[y1:y2, x1:x2] & b[y1:y2, x1:x2]).sum())
    return intersection / (int(a.sum()) + int(b.sum()) - intersection)


class LearnedProposer:
    needs_depth = False

    def __init__(self, net: ProposerNet, weights_sha256: str, config: LearnedConfig):
        self.net, self.weights_sha256, self.config = net, weights_sha256, config

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        import torch

        from ..masks import Proposals

        check_image(image)
        size = image.shape[:2]
        resized = resize_to_width(image, self.config.input_width)
        threads = torch.get_num_threads()
        torch.set_num_threads(self.config.threads)
        try:
            foreground, interior = predict(self.net, resized)
        finally:
            torch.set_num_threads(threads)
        masks, scores = decode(foreground, interior, self.config)
        if not masks:
            return Proposals.empty(size)
        return Proposals.from_small_masks(torch.from_numpy(np.stack(masks)), torch.tensor(scores), size)


def build_learned_proposer(weights=None, device: str = "cpu", config: LearnedConfig | None = None) -> Proposer:
    """The shipped learned proposer (or `weights`, a safetensors file of the same network) on `device`."""
    net, digest = load_proposer_net(weights)
    return LearnedProposer(net.to(device), digest, config or LearnedConfig())


SPEC = StageSpec(name="learned", build=build_learned_proposer, config=LearnedConfig)
