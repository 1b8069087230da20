"""Class-agnostic proposal quality: average precision at one IoU (COCO's 101-point interpolation) and recall."""

from __future__ import annotations

import numpy as np


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU [A, B] of xyxy boxes (exclusive max)."""
    if len(boxes_a) == 0 or len(boxes_b) == 0:
        return np.zeros((len(boxes_a), len(boxes_b)))
    a, b = boxes_a[:, None], boxes_b[None]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    return inter / np.maximum(area(a) + area(b) - inter, 1e-9)


def mask_iou(masks_a: np.ndarray, masks_b: np.ndarray) -> np.ndarray:
    """IoU [A, B] of bool masks [A, H, W] and [B, H, W]."""
    if len(masks_a) == 0 or len(masks_b) == 0:
        return np.zeros((len(masks_a), len(masks_b)))
    a = masks_a.reshape(len(masks_a), -1).astype(np.float32)
    b = masks_b.reshape(len(masks_b), -1).astype(np.float32)
    inter = a @ b.T
    return inter / np.maximum(a.sum(1)[:, None] + b.sum(1)[None] - inter, 1e-9)


def average_precision(ious: list[np.ndarray], scores: list[np.ndarray], threshold: float = 0.5) -> float:
    """AP over images: `ious[i]` [predictions, ground truths] of image i, `scores[i]` its predictions' scores.
    Predictions are matched greedily by score to the unmatched ground truth of highest IoU >= threshold."""
    records, total = [], 0
    for iou, score in zip(ious, scores, strict=True):
        total += iou.shape[1]
        taken = np.zeros(iou.shape[1], bool)
        for index in np.argsort(-score, kind="stable"):
            candidates = np.where(~taken & (iou[index] >= threshold), iou[index], -1.0)
            hit = iou.shape[1] > 0 and candidates.max() >= threshold
            if hit:
                taken[int(candidates.argmax())] = True
            records.append((float(score[index]), hit))
    if total == 0:
        return float("nan")
    records.sort(key=lambda item: -item[0])
    hits = np.array([hit for _, hit in records], dtype=np.float64)
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    recall = tp / total
    precision = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision
    ap = 0.0
    for level in np.linspace(0, 1, 101):
        above = np.nonzero(recall >= level)[0]
        ap += precision[above[0]] if len(above) else 0.0
    return ap / 101


def recall(ious: list[np.ndarray], threshold: float = 0.5) -> float:
    """Fraction of ground truths that some prediction overlaps at IoU >= threshold."""
    found = sum(int((iou.max(axis=0) >= threshold).sum()) if iou.size else 0 for iou in ious)
    total = sum(iou.shape[1] for iou in ious)
    return found / total if total else float("nan")
