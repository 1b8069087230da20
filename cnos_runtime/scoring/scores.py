"""SAM-6D's appearance, visible-ratio and geometric scores on tensors, and the final score that combines them.

After SAM-6D's ISM (JiehongLin/SAM-6D @1c2543b, `SAM-6D/Instance_Segmentation_Model/`): `model/loss.py`
(`MaskedPatch_MatrixSimilarity.compute_straight` and `compute_visible_ratio`), `model/dinov2.py`
(`compute_cls_and_patch_features`: a patch is valid by its mask coverage, invalid patch vectors are zero),
`model/detector.py` (`project_template_to_image`, `compute_geometric_score`, the final score),
`utils/bbox_utils.py` (`compute_iou`) and `utils/trimesh_utils.py` (`depth_image_to_pointcloud_translate_torch`).

Each score comes two ways. `exact=True` (`--scoring sam6d`) gives SAM-6D's numbers: a patch is valid when its
mask covers more than half of it; the appearance takes each proposal patch's best cosine over all template
patches, the zeroed invalid ones included (so it is floored at 0 where the template has any), divided by the
proposal's non-zero patches + 1e-6; the visible ratio divides the template patches matched above the
threshold by those whose best cosine is not zero (+ 1e-6); the geometric box is the model points rotated,
their origin put at the depth mean, projected, truncated to integers and clamped to [0, W - 1] x [0, H - 1],
its IoU with the proposal's last-pixel-inclusive box computed as SAM-6D does, without + 1. One SAM-6D bug is
kept fixed: its IoU is 0 for every proposal of the image as soon as one pair does not overlap; here each pair
is on its own (what SAM-6D gives one proposal at a time).

`exact=False` (`--scoring sam6d+`): the project's choices. A patch is valid from half covered; the
appearance is the mean best cosine over valid patches only; the visible ratio divides by all valid template
patches; the geometric box is exclusive in the pixel-index frame of the mask boxes (`projected_boxes`), and
the points are placed by their visible side (`geometric_scores`). Both give a proposal without depth no
geometric score (SAM-6D gives it a zero translation): the final score is then the mean of the other two.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from ..masks import MaskRegions

FORMULA_RGBD = "(semantic + appearance + geometric * visible) / (2 + visible)"
FORMULA_RGB = "(semantic + appearance) / 2"
EPSILON = 1e-6  # SAM-6D's, added to the patch counts it divides by


def patch_coverage(masks: torch.Tensor, patch_size: int) -> torch.Tensor:
    """The share [N, grid * grid] of each patch (row-major) that the crop masks [N, S, S] cover."""
    return F.avg_pool2d(masks[:, None].float(), patch_size, stride=patch_size).flatten(1)


def valid_patches(coverage: torch.Tensor, threshold: float, exact: bool = True) -> torch.Tensor:
    """Whether each patch counts: coverage above `threshold` (SAM-6D), or from it on (`exact=False`)."""
    return coverage > threshold if exact else coverage >= threshold


def _similarity(query: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """Cosines [N, P, Q] between paired sets of unit patch descriptors [N, P, C] and [N, Q, C]."""
    return torch.bmm(query.float(), template.float().transpose(1, 2))


def _zeroed(patches: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """SAM-6D's patch vectors: invalid ones are zero."""
    return patches.float() * valid[..., None]


def appearance_scores(query: torch.Tensor, query_valid: torch.Tensor, template: torch.Tensor,
                      template_valid: torch.Tensor, exact: bool = True) -> torch.Tensor:
    """Per pair [N]: the mean over the proposal's patches of each one's best cosine with the template's,
    clamped to [0, 1] (see the module docstring for the two ways).

    query [N, P, C] / template [N, Q, C]: unit patch descriptors; *_valid: bool [N, P] / [N, Q].
    """
    if exact:
        zeroed = _zeroed(query, query_valid)
        similarity = _similarity(zeroed, _zeroed(template, template_valid))
        count = torch.count_nonzero(zeroed.sum(dim=-1), dim=-1)
        return (similarity.amax(dim=2).sum(dim=1) / (count + EPSILON)).clamp(0.0, 1.0)
    similarity = _similarity(query, template).masked_fill(~template_valid[:, None, :], float("-inf"))
    best = similarity.amax(dim=2).masked_fill(~query_valid, 0.0)
    best = best.nan_to_num(neginf=0.0)  # no valid template patch: nothing matches
    count = query_valid.sum(dim=1)
    scores = best.sum(dim=1) / count.clamp(min=1)
    return torch.where(count > 0, scores, torch.zeros_like(scores)).clamp(0.0, 1.0)


def visible_ratios(query: torch.Tensor, query_valid: torch.Tensor, template: torch.Tensor,
                   template_valid: torch.Tensor, threshold: float = 0.5, exact: bool = True) -> torch.Tensor:
    """Per pair [N]: the share of the template's patches whose best cosine over the proposal's patches is above
    `threshold`; of those with a non-zero best (SAM-6D), or of all valid ones (`exact=False`; 0 without)."""
    if exact:
        best = _similarity(_zeroed(query, query_valid), _zeroed(template, template_valid)).amax(dim=1)
        matched = torch.count_nonzero(best * (best > threshold), dim=1)
        return matched / (torch.count_nonzero(best, dim=1) + EPSILON)
    similarity = _similarity(query, template).masked_fill(~query_valid[:, :, None], float("-inf"))
    matched = (similarity.amax(dim=1) > threshold) & template_valid
    return matched.sum(dim=1) / template_valid.sum(dim=1).clamp(min=1)


def depth_translations(regions: MaskRegions, depth: torch.Tensor,
                       K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean [N, 3] (mm, camera frame) of each mask's back-projected pixels with depth, and whether it
    has any (bool [N]). Pixel (u, v) is column u, row v; depth [H, W] in mm, 0 = missing; K 3x3. Each mask
    is read through its crop, in float64, so memory follows the masks, not the image."""
    depth = torch.as_tensor(depth)
    sums = torch.zeros((len(regions), 4), dtype=torch.float64)
    for index, crop in enumerate(regions.crops):
        x1, y1, _, _ = regions.offsets[index].tolist()
        rows, cols = torch.nonzero(crop, as_tuple=True)
        z = regions.window(index, depth)[rows, cols].double()
        u, v = (cols + x1).double(), (rows + y1).double()
        sums[index] = torch.stack([z.sum(), (u * z).sum(), (v * z).sum(), (z > 0).sum().double()])
    count = sums[:, 3]
    has_depth = count > 0
    mean_z, mean_uz, mean_vz = (sums[:, :3] / count.clamp(min=1)[:, None]).unbind(dim=1)
    K = K.double()
    x = (mean_uz - K[0, 2] * mean_z) / K[0, 0]
    y = (mean_vz - K[1, 2] * mean_z) / K[1, 1]
    return torch.stack([x, y, mean_z], dim=1).float(), has_depth


def projected_boxes(points: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, K: torch.Tensor,
                    size: tuple[int, int]) -> torch.Tensor:
    """xyxy boxes [N, 4] (max exclusive, clamped to the image `size` (H, W)) of model points [N, M, 3] (mm)
    posed by rotations [N, 3, 3] and translations [N, 3] and projected with K.

    Pixel centres are at integer coordinates, so a point at u falls in column round(u): the box of
    projections [u_min, u_max] is [u_min + 0.5, u_max + 0.5) in the pixel-index frame of mask boxes.
    """
    camera = points.float() @ rotations.float().transpose(1, 2) + translations.float()[:, None, :]
    homogeneous = camera @ K.float().T
    uv = homogeneous[..., :2] / homogeneous[..., 2:].clamp(min=1e-6)
    low, high = uv.amin(dim=1) + 0.5, uv.amax(dim=1) + 0.5
    height, width = size
    limits = torch.tensor([width, height], dtype=uv.dtype, device=uv.device)
    return torch.cat([torch.minimum(low.clamp(min=0), limits), torch.minimum(high.clamp(min=0), limits)], dim=1)


def _areas(boxes: torch.Tensor) -> torch.Tensor:
    return (boxes[:, 2:] - boxes[:, :2]).clamp(min=0).prod(dim=1)


def paired_box_iou(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """IoU [N] of xyxy boxes first[i] and second[i] (0 for disjoint or empty boxes)."""
    top_left = torch.maximum(first[:, :2], second[:, :2])
    bottom_right = torch.minimum(first[:, 2:], second[:, 2:])
    intersection = (bottom_right - top_left).clamp(min=0).prod(dim=1)
    union = _areas(first) + _areas(second) - intersection
    return torch.where(union > 0, intersection / union.clamp(min=1e-12), torch.zeros_like(union))


def visible_side_centres(points: torch.Tensor, K: torch.Tensor, grid: int = 32,
                          tolerance: float = 0.02) -> torch.Tensor:
    """The mean [N, 3] of the camera-frame points [N, M, 3] that the camera sees: a `grid` x `grid` z-buffer
    over each object's projected box keeps the points within `tolerance` x the object's size of the
    nearest point in their cell."""
    homogeneous = points @ K.float().T
    uv = homogeneous[..., :2] / homogeneous[..., 2:].clamp(min=1e-6)
    low = uv.amin(dim=1, keepdim=True)
    span = (uv.amax(dim=1, keepdim=True) - low).clamp(min=1e-6)
    cells = ((uv - low) / span * (grid - 1)).round().long()
    index = cells[..., 1] * grid + cells[..., 0]
    z = points[..., 2]
    nearest = z.new_full((len(points), grid * grid), float("inf")).scatter_reduce(1, index, z, "amin")
    size = (points.amax(dim=1) - points.amin(dim=1)).norm(dim=1, keepdim=True)  # [N, 1]
    visible = (z <= nearest.gather(1, index) + tolerance * size).float()
    return (points * visible[..., None]).sum(dim=1) / visible.sum(dim=1, keepdim=True)


def geometric_scores(points: torch.Tensor, rotations: torch.Tensor, regions: MaskRegions, boxes: torch.Tensor,
                     depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """SAM-6D's geometric score [N]: the IoU of each proposal's box with the box of its object's points
    [N, M, 3] rotated by its best template's rotation [N, 3, 3], moved to the mean of the proposal's
    back-projected depth and projected with K; and whether the proposal had depth (bool [N]; else 0).

    Where the rotated points are moved differs from SAM-6D, which puts the model's origin at the depth's
    mean. That mean is the middle of the surface the camera sees, so here, after a first placement of the
    points' centre there, the middle of the points the camera sees (`visible_side_centres`) is moved there:
    the box does not depend on where a model has its origin (the add-on's assets have it at the base)
    nor grows because the visible surface is nearer than the object's middle. A flat, centred object facing
    the camera is placed the same way by both.
    """
    translations, has_depth = depth_translations(regions, depth, K)
    translations, K = translations.to(points.device)[:, None, :], K.to(points.device)
    rotated = points.float() @ rotations.float().transpose(1, 2)
    placed = rotated - rotated.mean(dim=1, keepdim=True) + translations
    placed = placed - visible_side_centres(placed, K)[:, None, :] + translations
    identity = torch.zeros_like(translations[:, 0])
    projected = projected_boxes(placed, torch.eye(3, device=points.device).expand(len(points), 3, 3), identity, K,
                                regions.size)
    scores = paired_box_iou(projected, boxes.to(projected.device).float())
    return torch.where(has_depth.to(scores.device), scores, torch.zeros_like(scores)), has_depth


def inclusive_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """xyxy boxes with max exclusive -> SAM's, whose max is the last pixel (x1 - 1, y1 - 1)."""
    return boxes - boxes.new_tensor([0, 0, 1, 1])


def sam6d_box_iou(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """IoU [N] of xyxy boxes first[i] and second[i] as SAM-6D's `compute_iou` (sizes x1 - x0, no + 1), 0 for
    a pair whose intersection is empty in either direction, each pair on its own."""
    first, second = first.float(), second.float()
    size = (torch.minimum(first[:, 2:], second[:, 2:]) - torch.maximum(first[:, :2], second[:, :2]))
    intersection = size.prod(dim=1)
    union = (first[:, 2:] - first[:, :2]).prod(dim=1) + (second[:, 2:] - second[:, :2]).prod(dim=1) - intersection
    overlap = (size > 0).all(dim=1)
    return torch.where(overlap, intersection / torch.where(overlap, union, torch.ones_like(union)),
                       torch.zeros_like(union))


def sam6d_projected_boxes(points: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor,
                          K: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """SAM-6D's xyxy boxes [N, 4] (integers, max inclusive) of model points [N, M, 3] rotated, their origin moved
    to the translations [N, 3] and projected with K: pixel coordinates truncated toward zero, clamped to the
    image `size` (H, W)."""
    camera = points.float() @ rotations.float().transpose(1, 2) + translations.float()[:, None, :]
    homogeneous = camera @ K.float().T
    uv = (homogeneous[..., :2] / homogeneous[..., 2:].clamp(min=1e-6)).to(torch.int32)
    height, width = size
    u, v = uv[..., 0].clamp(0, width - 1), uv[..., 1].clamp(0, height - 1)
    return torch.stack([u.amin(dim=1), v.amin(dim=1), u.amax(dim=1), v.amax(dim=1)], dim=1)


def sam6d_geometric_scores(points: torch.Tensor, rotations: torch.Tensor, regions: MaskRegions, boxes: torch.Tensor,
                           depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """SAM-6D's geometric score [N] (`project_template_to_image` + `compute_geometric_score`): the IoU
    (`sam6d_box_iou`) of each proposal's box (xyxy, max exclusive, made inclusive here) with the box of its
    object's points [N, M, 3] (mm) rotated by the best template's rotation, the model's origin at the mean of
    the proposal's back-projected depth; and whether the proposal had depth (bool [N]; else 0)."""
    translations, has_depth = depth_translations(regions, depth, K)
    K = K.to(points.device)
    projected = sam6d_projected_boxes(points, rotations, translations.to(points.device), K, tuple(depth.shape))
    scores = sam6d_box_iou(projected, inclusive_boxes(boxes.to(projected.device)))
    return torch.where(has_depth.to(scores.device), scores, torch.zeros_like(scores)), has_depth


def final_scores(semantic: torch.Tensor, appearance: torch.Tensor, geometric: torch.Tensor | None = None,
                 visible: torch.Tensor | None = None) -> torch.Tensor:
    """(semantic + appearance + geometric * visible) / (2 + visible); without geometric, the mean of the two."""
    if geometric is None:
        return (semantic + appearance) / 2
    return (semantic + appearance + geometric * visible) / (2 + visible)
