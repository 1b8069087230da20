"""`classical` proposals: no weights, no network. Felzenszwalb superpixels grouped selective-search style.

For each Felzenszwalb scale, adjacent regions are merged greedily by colour-histogram, size and fill
similarity (Uijlings et al., "Selective Search for Object Recognition", 2013, without its texture term);
every region of the hierarchy is a candidate. A region's score is how distinct it was from the neighbour it
was finally merged into (1 - their colour-histogram intersection). Candidates over all scales are de-duplicated by
mask IoU.

Quality, honestly: this finds objects that differ in colour from their surroundings (objects on a plain
table, the synthetic scenes of the tests). Multi-coloured objects in clutter are often split or merged with
neighbours, and shadows join objects. Its masks are far worse than SAM's; use it to run the pipeline where no
checkpoint is available, not to measure accuracy.
"""

from __future__ import annotations

import heapq
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import ClassicalConfig
from ..stages import Option, StageSpec
from .base import Proposer, check_image, resize_to_width

if TYPE_CHECKING:
    from ..masks import Proposals

HISTOGRAM_BINS = 25
DEDUPE_GRID_STEP = 4  # mask IoU for de-duplication is computed on every 4th pixel


def colour_histograms(image: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    """Per-label colour histograms [count, 3 * bins], each L1-normalised over its three channels."""
    bins = (image.astype(np.int64) * HISTOGRAM_BINS) // 256
    flat_labels = labels.ravel()
    histograms = np.concatenate(
        [
            np.bincount(flat_labels * HISTOGRAM_BINS + bins[..., c].ravel(), minlength=count * HISTOGRAM_BINS)
            .reshape(count, HISTOGRAM_BINS)
            for c in range(3)
        ],
        axis=1,
    ).astype(np.float64)
    return histograms / np.maximum(histograms.sum(axis=1, keepdims=True), 1)


def adjacent_pairs(labels: np.ndarray) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b, of labels that touch horizontally or vertically."""
    pairs = np.concatenate(
        [
            np.stack([labels[:, :-1].ravel(), labels[:, 1:].ravel()], axis=1),
            np.stack([labels[:-1, :].ravel(), labels[1:, :].ravel()], axis=1),
        ]
    )
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    return {(int(a), int(b)) for a, b in pairs}


def group_regions(image: np.ndarray, labels: np.ndarray) -> tuple[list[list[int]], np.ndarray, np.ndarray, np.ndarray]:
    """Hierarchical grouping of superpixels: every region's member labels, pixel count, fill of its box and
    score in [0, 1]."""
    count = int(labels.max()) + 1
    image_area = float(labels.size)
    rows, cols = np.indices(labels.shape)
    sizes = list(np.bincount(labels.ravel(), minlength=count).astype(np.float64))
    boxes = [
        [rows_min, cols_min, rows_max, cols_max]
        for rows_min, cols_min, rows_max, cols_max in zip(
            np.minimum.reduceat(*_sorted_by_label(rows, labels)),
            np.minimum.reduceat(*_sorted_by_label(cols, labels)),
            np.maximum.reduceat(*_sorted_by_label(rows, labels)),
            np.maximum.reduceat(*_sorted_by_label(cols, labels)), strict=True,
        )
    ]
    histograms = list(colour_histograms(image, labels, count))
    members = [[label] for label in range(count)]
    neighbours: list[set[int]] = [set() for _ in range(count)]
    for a, b in adjacent_pairs(labels):
        neighbours[a].add(b)
        neighbours[b].add(a)

    def colour_similarity(a: int, b: int) -> float:
        return np.minimum(histograms[a], histograms[b]).sum() / 3.0

    def similarity(a: int, b: int) -> float:
        colour = colour_similarity(a, b)
        size = 1.0 - (sizes[a] + sizes[b]) / image_area
        (ya0, xa0, ya1, xa1), (yb0, xb0, yb1, xb1) = boxes[a], boxes[b]
        box_area = (max(ya1, yb1) - min(ya0, yb0) + 1) * (max(xa1, xb1) - min(xa0, xb0) + 1)
        fill = 1.0 - (box_area - sizes[a] - sizes[b]) / image_area
        return colour + size + fill

    heap = [(-similarity(a, b), a, b) for a in range(count) for b in neighbours[a] if a < b]
    heapq.heapify(heap)
    alive = [True] * count
    absorbed_at = [0.0] * count  # colour similarity to the region it merged into (0 = never absorbed)
    while heap:
        negative, a, b = heapq.heappop(heap)
        if not (alive[a] and alive[b]):
            continue
        new = len(sizes)
        alive[a] = alive[b] = False
        absorbed_at[a] = absorbed_at[b] = colour_similarity(a, b)
        sizes.append(sizes[a] + sizes[b])
        histograms.append((histograms[a] * sizes[a] + histograms[b] * sizes[b]) / sizes[new])
        boxes.append([min(boxes[a][0], boxes[b][0]), min(boxes[a][1], boxes[b][1]),
                      max(boxes[a][2], boxes[b][2]), max(boxes[a][3], boxes[b][3])])
        members.append(members[a] + members[b])
        neighbours.append((neighbours[a] | neighbours[b]) - {a, b})
        alive.append(True)
        absorbed_at.append(0.0)
        for other in neighbours[new]:
            neighbours[other] -= {a, b}
            neighbours[other].add(new)
            heapq.heappush(heap, (-similarity(other, new), other, new))
    box_areas = np.array([(y1 - y0 + 1) * (x1 - x0 + 1) for y0, x0, y1, x1 in boxes], dtype=np.float64)
    return members, np.asarray(sizes), np.asarray(sizes) / box_areas, 1.0 - np.asarray(absorbed_at)


def _sorted_by_label(values: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values sorted by label, start index of each label) for np.ufunc.reduceat over contiguous labels."""
    order = np.argsort(labels.ravel(), kind="stable")
    sorted_labels = labels.ravel()[order]
    starts = np.flatnonzero(np.r_[True, sorted_labels[1:] != sorted_labels[:-1]])
    return values.ravel()[order], starts


def deduplicate(masks: np.ndarray, scores: np.ndarray, iou: float, limit: int) -> np.ndarray:
    """Indices of masks [N, h, w] kept greedily by score, dropping any whose IoU with a kept one reaches `iou`."""
    import torch

    grid = torch.from_numpy(masks.reshape(len(masks), -1)).float()
    intersections = grid @ grid.T
    areas = intersections.diagonal()
    ious = (intersections / (areas[:, None] + areas[None, :] - intersections).clamp(min=1)).numpy()
    suppressed = np.zeros(len(masks), dtype=bool)
    kept: list[int] = []
    for index in np.argsort(-scores, kind="stable"):
        if suppressed[index]:
            continue
        kept.append(int(index))
        if len(kept) == limit:
            break
        suppressed |= ious[index] >= iou
    return np.asarray(kept, dtype=np.int64)


class ClassicalProposer:
    """Multi-scale Felzenszwalb + hierarchical grouping on the image resized to `config.input_width`."""

    def __init__(self, config: ClassicalConfig = ClassicalConfig()):
        self.config = config

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        import torch
        from skimage.segmentation import felzenszwalb

        from ..masks import Proposals

        check_image(image)
        config = self.config
        small = resize_to_width(image, config.input_width)
        area = small.shape[0] * small.shape[1]
        min_size = max(1, round(config.min_segment_fraction * area))
        grid_masks, lookups, label_maps, scores = [], [], [], []
        for scale in config.scales:
            labels = felzenszwalb(small, scale=scale, sigma=config.sigma, min_size=min_size)
            members, sizes, fills, region_scores = group_regions(small, labels)
            fraction = sizes / area
            candidates = np.flatnonzero((fraction >= config.min_area_fraction) & (fraction <= config.max_area_fraction)
                                        & (fills >= config.min_fill))
            candidates = candidates[np.argsort(-region_scores[candidates], kind="stable")][: config.max_proposals]
            lookup = np.zeros((len(candidates), int(labels.max()) + 1), dtype=bool)
            for row, region in enumerate(candidates):
                lookup[row, members[region]] = True
            grid_masks.append(lookup[:, labels[::DEDUPE_GRID_STEP, ::DEDUPE_GRID_STEP]])
            lookups += list(lookup)
            label_maps += [labels] * len(candidates)
            scores.append(region_scores[candidates])
        scores = np.concatenate(scores).astype(np.float32)
        if len(scores) == 0:
            return Proposals.empty(image.shape[:2])
        kept = deduplicate(np.concatenate(grid_masks), scores, config.dedupe_iou, config.max_proposals)
        masks = torch.from_numpy(np.stack([lookups[index][label_maps[index]] for index in kept]))
        return Proposals.from_small_masks(masks, torch.from_numpy(scores[kept]), image.shape[:2])


def build_classical_proposer(weights=None, device: str = "cpu", config: ClassicalConfig | None = None) -> Proposer:
    """The weight-free proposer; `weights` and `device` are accepted for the registry and must be unset."""
    if weights is not None:
        from ..errors import CnosError

        raise CnosError(f"the classical proposer uses no weights, but got {weights}")
    return ClassicalProposer(config or ClassicalConfig())


SPEC = StageSpec(
    name="classical", build=build_classical_proposer, config=ClassicalConfig,
    options=(Option("--classical-width", "input_width",
                    "width the image is resized to for --proposals classical (smaller is faster, coarser)"),),
)
