"""`learned` proposals: a class-agnostic instance segmenter trained by this project on its own PBR renders.

The network (`learned_net.ProposerNet`, EfficientNet-Lite0 + a light decoder) predicts per pixel whether it
belongs to an object and its normalised distance to the object's border (1 at the centre); it runs on the
image at a few widths (objects of any size meet the training renders' scale at one of them). Instances are
cut deep-watershed style: at each interior level, the connected components above it seed a watershed of the
distance map inside the foreground; every region at every level and scale is a candidate (a hierarchy, as
SAM's automatic generator gives several granularities), and so is the union of two nearby regions of similar
colour (an object cut in two by its texture or by an occluder). Candidates are ranked, de-duplicated by
mask IoU and capped. A region's heuristic score is its mean foreground probability times its peak interior
distance; with `LearnedConfig.objectness` (`--learned-objectness`) the learned objectness model
(`objectness.py`) scores it from that and a few more numbers of the maps. The weights ship with the package
(`proposals/weights/`, sha256 in `weights.SHIPPED`); nothing is downloaded.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CnosError
from ..stages import Option, StageSpec
from .base import Proposer, check_image, resize_to_width
from .objectness import Objectness, region_features

if TYPE_CHECKING:
    from ..masks import Proposals
    from .learned_net import ProposerNet

WEIGHTS_DIR = Path(__file__).with_name("weights")
WEIGHTS_FILE = WEIGHTS_DIR / "proposer_lite0.safetensors"
MULTIPLE = 32  # the network's total stride: inputs are padded to a multiple of it


@dataclass(frozen=True)
class LearnedConfig:
    """The learned proposer's inference and decoding.

    widths: the network runs on the image resized to each of these widths (objects show at the training
        renders' sizes at one of them); its maps are brought to the largest one's output size and decoded
        together.
    foreground: probability above which a pixel belongs to some object.
    levels: interior-distance thresholds whose components seed one watershed each.
    merge_levels: at these levels, the union of two regions within `merge_gap` output pixels of each other
        whose colour histograms (Lab, 8 bins a channel) intersect at least `merge_colour` is a candidate too
        (an object cut in two by its texture or by an occluder), scored `merge_penalty` times the lower score.
    min_area_fraction / max_area_fraction: candidates outside these fractions of the image are dropped.
    dedupe_iou: a candidate whose mask IoU with a better one reaches this is dropped.
    threads: torch CPU threads for the network (1 is fastest on a loaded machine).
    objectness: rank (and score) the candidates by the learned objectness model (`objectness.py`, weights
        shipped beside the network's); False (the default): by the heuristic score.
    """

    widths: tuple[int, ...] = (320, 480, 640)
    foreground: float = 0.5
    levels: tuple[float, ...] = (0.1, 0.25, 0.4, 0.55, 0.7)
    merge_levels: tuple[float, ...] = (0.1, 0.25, 0.4)
    merge_gap: int = 8
    merge_colour: float = 0.5
    merge_penalty: float = 0.9
    min_area_fraction: float = 4e-4
    max_area_fraction: float = 0.5
    max_proposals: int = 200
    dedupe_iou: float = 0.75
    threads: int = 1
    objectness: bool = False

    def __post_init__(self):
        if not self.widths or min(self.widths) < MULTIPLE or self.max_proposals < 1 or self.merge_gap < 0:
            raise CnosError(f"LearnedConfig: widths >= {MULTIPLE} (at least one), max_proposals >= 1 and "
                            f"merge_gap >= 0, got {self.widths}, {self.max_proposals}, {self.merge_gap}")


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


def predict(net: ProposerNet, image: np.ndarray, size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Foreground and interior-distance probabilities [h, w] at half the image's resolution, or at `size`
    (h, w) (uint8 RGB in)."""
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
        logits = logits[:, :, :(height + 1) // 2, :(width + 1) // 2]
        if size is not None and tuple(logits.shape[-2:]) != tuple(size):
            logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
    probabilities = torch.sigmoid(logits[0]).cpu().numpy()
    return probabilities[0], probabilities[1]


@dataclass
class Region:
    """A candidate mask kept as its crop: `crop` bool at rows `top`.., columns `left`..; `features`: its
    `objectness.FEATURES`."""

    score: float
    top: int
    left: int
    crop: np.ndarray
    features: np.ndarray | None = None

    def __post_init__(self):
        self.area = int(self.crop.sum())
        self.bottom, self.right = self.top + self.crop.shape[0], self.left + self.crop.shape[1]

    def overlap(self, other: Region) -> int:
        top, bottom = max(self.top, other.top), min(self.bottom, other.bottom)
        left, right = max(self.left, other.left), min(self.right, other.right)
        if top >= bottom or left >= right:
            return 0
        return int((self.crop[top - self.top:bottom - self.top, left - self.left:right - self.left]
                    & other.crop[top - other.top:bottom - other.top, left - other.left:right - other.left]).sum())

    def iou(self, other: Region) -> float:
        intersection = self.overlap(other)
        return intersection / (self.area + other.area - intersection) if intersection else 0.0

    def union(self, other: Region, score: float) -> Region:
        top, left = min(self.top, other.top), min(self.left, other.left)
        crop = np.zeros((max(self.bottom, other.bottom) - top, max(self.right, other.right) - left), bool)
        for part in (self, other):
            crop[part.top - top:part.bottom - top, part.left - left:part.right - left] |= part.crop
        return Region(score, top, left, crop)

    def full(self, shape: tuple[int, ...]) -> np.ndarray:
        mask = np.zeros(shape, bool)
        mask[self.top:self.bottom, self.left:self.right] = self.crop
        return mask


def _level_regions(foreground: np.ndarray, interior: np.ndarray, inside: np.ndarray, level: float,
                   area_range: tuple[float, float], scale: float, describe: bool) -> list[Region]:
    """The watershed regions of the interior map seeded by its components above `level` (at level 0: the
    foreground's components), with their features if `describe`."""
    from scipy import ndimage
    from skimage.segmentation import watershed

    markers, count = ndimage.label(inside & (interior > level))
    if count == 0:
        return []
    labels = markers if level == 0.0 else watershed(-interior, markers, mask=inside)
    regions = []
    for label, (rows, cols) in enumerate(ndimage.find_objects(labels), start=1):
        crop = labels[rows, cols] == label
        pixels = int(crop.sum())
        if area_range[0] <= pixels <= area_range[1]:
            score = float(foreground[rows, cols][crop].mean() * interior[rows, cols][crop].max())
            features = (region_features(crop, rows.start, cols.start, foreground, interior, score, level, scale, False)
                        if describe else None)
            regions.append(Region(score, rows.start, cols.start, crop, features))
    return regions


def _colour_histogram(lab: np.ndarray, region: Region, bins: int = 8) -> np.ndarray:
    pixels = lab[region.top:region.bottom, region.left:region.right][region.crop].astype(np.int64) * bins // 256
    histogram = np.concatenate([np.bincount(pixels[:, c], minlength=bins) for c in range(3)]).astype(np.float64)
    return histogram / histogram.sum()


def _merges(regions: list[Region], lab: np.ndarray, maps: tuple[np.ndarray, np.ndarray], config: LearnedConfig,
            max_area: float, level: float, scale: float, describe: bool) -> list[Region]:
    """Unions of region pairs within `merge_gap` pixels of each other and of similar colour, with their
    features if `describe`."""
    import cv2

    gap = config.merge_gap
    kernel = np.ones((2 * gap + 1, 2 * gap + 1), np.uint8)
    histograms = [_colour_histogram(lab, region) for region in regions]
    grown = [Region(0.0, r.top - gap, r.left - gap, cv2.dilate(np.pad(r.crop, gap).astype(np.uint8), kernel) > 0)
             for r in regions]
    merged = []
    for i, j in itertools.combinations(range(len(regions)), 2):
        a, b = regions[i], regions[j]
        if (a.area + b.area <= max_area and np.minimum(histograms[i], histograms[j]).sum() >= config.merge_colour
                and grown[i].overlap(b)):
            union = a.union(b, config.merge_penalty * min(a.score, b.score))
            if describe:
                union.features = region_features(union.crop, union.top, union.left, *maps, union.score, level,
                                                 scale, True)
            merged.append(union)
    return merged


def candidates(maps: list[tuple[np.ndarray, np.ndarray]], image: np.ndarray, config: LearnedConfig,
               scales: list[float] | None = None, describe: bool = True) -> list[Region]:
    """Every candidate region, with its features if `describe`, from (foreground, interior) probability
    maps of one size (one pair per scale; `scales`: each one's width over the largest, default 1) and the
    image (any size; its colours decide the merges)."""
    import cv2

    shape = maps[0][0].shape
    area = shape[0] * shape[1]
    area_range = (config.min_area_fraction * area, config.max_area_fraction * area)
    lab = cv2.cvtColor(cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2LAB)
    found: list[Region] = []
    for (foreground, interior), scale in zip(maps, scales or [1.0] * len(maps), strict=True):
        inside = foreground > config.foreground
        for level in (0.0, *config.levels):
            regions = _level_regions(foreground, interior, inside, level, area_range, scale, describe)
            found += regions
            if level in config.merge_levels:
                found += _merges(regions, lab, (foreground, interior), config, area_range[1], level, scale,
                                 describe)
    return found


def select(regions: list[Region], config: LearnedConfig) -> list[Region]:
    """The regions best score first, less those whose mask IoU with a better one reaches `dedupe_iou`, at
    most `max_proposals`."""
    regions = sorted(regions, key=lambda region: -region.score)
    kept: list[Region] = []
    boxes = np.zeros((config.max_proposals, 5))  # top, bottom, left, right, area of the kept regions
    for candidate in regions:
        k = boxes[:len(kept)]
        # mask IoU can reach dedupe_iou only where the boxes meet and the areas are within that ratio
        near = np.nonzero((k[:, 0] < candidate.bottom) & (k[:, 1] > candidate.top) & (k[:, 2] < candidate.right)
                          & (k[:, 3] > candidate.left) & (k[:, 4] >= config.dedupe_iou * candidate.area)
                          & (candidate.area >= config.dedupe_iou * k[:, 4]))[0]
        if all(candidate.iou(kept[index]) < config.dedupe_iou for index in near):
            boxes[len(kept)] = candidate.top, candidate.bottom, candidate.left, candidate.right, candidate.area
            kept.append(candidate)
            if len(kept) == config.max_proposals:
                break
    return kept


def decode(maps: list[tuple[np.ndarray, np.ndarray]], image: np.ndarray, config: LearnedConfig,
           scales: list[float] | None = None, objectness: Objectness | None = None) -> list[Region]:
    """The proposals' regions, best first: `candidates` scored by `objectness` (when given), then `select`."""
    regions = candidates(maps, image, config, scales, describe=objectness is not None)
    if objectness is not None and regions:
        features = np.stack([region.features for region in regions if region.features is not None])
        for region, score in zip(regions, objectness(features), strict=True):
            region.score = float(score)
    return select(regions, config)


class LearnedProposer:
    needs_depth = False

    def __init__(self, net: ProposerNet, weights_sha256: str, config: LearnedConfig,
                 objectness: Objectness | None = None):
        self.net, self.weights_sha256, self.config, self.objectness = net, weights_sha256, config, objectness

    def maps(self, image: np.ndarray) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[float], np.ndarray]:
        """The network's (foreground, interior) maps at every width, brought to the largest one's output size
        (half its resolution), each width over the largest, and the image at the largest width."""
        import torch

        widths = sorted(self.config.widths)
        resized = [resize_to_width(image, width) for width in widths]
        shape = ((resized[-1].shape[0] + 1) // 2, (resized[-1].shape[1] + 1) // 2)
        threads = torch.get_num_threads()
        torch.set_num_threads(self.config.threads)
        try:
            return [predict(self.net, scaled, shape) for scaled in resized], [w / widths[-1] for w in widths], \
                resized[-1]
        finally:
            torch.set_num_threads(threads)

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        import torch

        from ..masks import MaskRegions, Proposals

        check_image(image)
        size = image.shape[:2]
        maps, scales, largest = self.maps(image)
        shape = maps[0][0].shape
        threads = torch.get_num_threads()
        torch.set_num_threads(self.config.threads)
        try:
            regions = decode(maps, largest, self.config, scales, self.objectness)
            if not regions:
                return Proposals.empty(size)
            crops = MaskRegions.from_small_crops([region.crop for region in regions],
                                                 [(region.top, region.left) for region in regions], shape, size)
            return Proposals.of_regions(crops, torch.tensor([region.score for region in regions]))
        finally:
            torch.set_num_threads(threads)


def build_learned_proposer(weights=None, device: str = "cpu", config: LearnedConfig | None = None) -> Proposer:
    """The shipped learned proposer (or `weights`, a safetensors file of the same network) on `device`."""
    config = config or LearnedConfig()
    net, digest = load_proposer_net(weights)
    return LearnedProposer(net.to(device), digest, config, Objectness.load() if config.objectness else None)


SPEC = StageSpec(
    name="learned", build=build_learned_proposer, config=LearnedConfig,
    options=(Option("--learned-objectness", "objectness",
                    "--proposals learned ranks its candidates by the learned objectness score"),),
)
