"""CNOS matching: proposals against the template bank by cosine similarity, then threshold, top N and NMS."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torchvision.ops import batched_nms

from ..config import AGGREGATIONS, MatchingConfig
from ..errors import CnosError

# Similarity entries materialised at once (proposals x objects x views); bounds memory for big banks.
MAX_CHUNK_ELEMENTS = 16_000_000


@dataclass
class MatchResult:
    """Kept proposals, best first: index into the proposals, index into the bank's objects, score."""

    proposal_index: torch.Tensor  # int64 [D]
    obj_index: torch.Tensor  # int64 [D]
    score: torch.Tensor  # float32 [D]


def aggregate_views(similarity: torch.Tensor, aggregation: str, top_k: int) -> torch.Tensor:
    """Reduce per-view similarities [P, O, V] to per-object scores [P, O].

    `median` is torch's: the lower of the two middle values for an even view count, as the reference code.
    `mean_top_k` averages the k best views (all views when an object has fewer than k).
    """
    if aggregation == "mean":
        return similarity.mean(dim=-1)
    if aggregation == "median":
        return similarity.median(dim=-1).values
    if aggregation == "max":
        return similarity.amax(dim=-1)
    if aggregation == "mean_top_k":
        k = min(top_k, similarity.shape[-1])
        return similarity.topk(k, dim=-1).values.mean(dim=-1)
    raise CnosError(f"unknown aggregation {aggregation!r}; expected one of {', '.join(AGGREGATIONS)}")


def object_scores(query: torch.Tensor, bank: torch.Tensor, aggregation: str, top_k: int) -> torch.Tensor:
    """Per-proposal, per-object scores [P, O]: cosine similarity clamped to [0, 1], aggregated over views."""
    if query.ndim != 2 or bank.ndim != 3 or query.shape[1] != bank.shape[2]:
        raise CnosError(
            f"descriptor shapes do not match: proposals {tuple(query.shape)}, bank {tuple(bank.shape)} "
            "(expected [P, C] and [O, V, C])"
        )
    num_objects, num_views, dim = bank.shape
    templates = bank.float().reshape(num_objects * num_views, dim)  # a view: the bank is not copied
    inverse_norms = torch.linalg.vector_norm(templates, dim=1).clamp_(min=1e-12).reciprocal_()
    query = F.normalize(query.float(), dim=-1)
    chunk = max(1, MAX_CHUNK_ELEMENTS // max(1, num_objects * num_views))
    scores = []
    for rows in query.split(chunk):
        similarity = (rows @ templates.T).mul_(inverse_norms).clamp_(0.0, 1.0)
        scores.append(aggregate_views(similarity.view(len(rows), num_objects, num_views), aggregation, top_k))
    return torch.cat(scores) if scores else query.new_zeros((0, num_objects))


def match(query: torch.Tensor, bank: torch.Tensor, boxes: torch.Tensor, config: MatchingConfig) -> MatchResult:
    """Assign each proposal its best object; keep scores above the threshold, the top N, then per-object NMS.

    query: [P, C] proposal descriptors; bank: [O, V, C] template descriptors; boxes: [P, 4] xyxy for the NMS
    (the geometry's, see `preprocess.geometry_boxes`).
    """
    if len(boxes) != len(query):
        raise CnosError(f"{len(query)} proposal descriptors but {len(boxes)} boxes")
    with torch.inference_mode():
        scores, obj_index = object_scores(query, bank, config.aggregation, config.top_k).max(dim=-1)
        candidates = torch.nonzero(scores > config.threshold).flatten()
        kept = best_per_object(candidates, scores, obj_index, boxes, config)
        return MatchResult(proposal_index=kept, obj_index=obj_index[kept], score=scores[kept])


def best_per_object(candidates: torch.Tensor, scores: torch.Tensor, obj_index: torch.Tensor, boxes: torch.Tensor,
                    config: MatchingConfig) -> torch.Tensor:
    """Of the candidate proposal indexes, the `max_detections` best by score, then per-object box NMS; best first."""
    candidates = candidates[scores[candidates].argsort(descending=True, stable=True)][: config.max_detections]
    return candidates[batched_nms(boxes[candidates].float(), scores[candidates], obj_index[candidates], config.nms_iou)]
