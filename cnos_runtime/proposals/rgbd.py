"""`rgbd` proposals: no weights, no network. Objects are what stands on the support plane, cut by colour.

1. The depth map (mm, 0 = missing) is back-projected with K; Open3D's RANSAC (`segment_plane`) finds the
   dominant plane, the support. Points within `min_height` of it, or beyond it, are support or background.
2. Open3D's DBSCAN clusters the rest in 3D; a depth step between an occluder and what it hides separates
   them, so each cluster is one object or a few objects that touch.
3. Where depth cannot separate touching objects, SLIC superpixels grouped by colour (skimage's region
   adjacency graph, cut at `split_thresholds`) cut the cluster into parts; both the cluster and its parts
   are proposed, the parts at a lower score.
4. Holes that missing depth leaves (dark or shiny spots, the rims of objects) are filled, and the masks are
   resampled to the image's full resolution.

A cluster scores the share of its mask that has clustered depth; a part `part_score` times its cluster's.

Where it fails, honestly: objects without depth (transparent, black or specular surfaces where the sensor
returns nothing) are not proposed at all, and only their rim may be; stacked objects and objects in a box are
one cluster, cut only if their colours differ; flat objects thinner than `min_height` (a sheet of paper, a
coin) vanish into the plane; a scene with no dominant plane (an object held in a hand) loses its largest
planar face instead.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import RgbdConfig
from ..depth import check_depth
from ..errors import CnosError
from ..stages import StageSpec
from .base import Proposer, check_image, resize_to_width
from .classical import DEDUPE_GRID_STEP, deduplicate

if TYPE_CHECKING:
    from ..masks import Proposals

PLANE_FIT_POINTS = 20_000  # the plane is fitted to every k-th point, at most about this many
LIGHTNESS_WEIGHT = 0.5  # colour splits count CIELAB lightness at half weight: shading rarely cuts an object


def fill_missing(mask: np.ndarray, unassigned: np.ndarray, support: np.ndarray, depth: np.ndarray,
                 grow_px: int) -> np.ndarray:
    """The mask grown `grow_px` pixels into unassigned pixels (no depth, or DBSCAN noise), and its enclosed
    holes filled unless they mostly show the support (the table through a mug's handle) or something in
    front of the object: a hole fills when it mostly lacks depth, or lies behind its rim (a container's
    inside seen through its opening)."""
    import cv2
    from skimage.measure import label, regionprops

    mask = mask.copy()
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(grow_px):
        mask |= cv2.dilate(mask.view(np.uint8), kernel).astype(bool) & unassigned
    holes = label(~mask, connectivity=1)
    border = set(np.unique(np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]])).tolist())
    for region in regionprops(holes):
        if region.label in border:
            continue
        inside = tuple(region.coords.T)
        if support[inside].mean() >= 0.5:
            continue
        if unassigned[inside].mean() < 0.5:
            hole = holes == region.label
            rim = cv2.dilate(hole.view(np.uint8), kernel).astype(bool) & mask & (depth > 0)
            seen = depth[inside][depth[inside] > 0]
            if not rim.any() or np.median(seen) < np.median(depth[rim]):
                continue
        mask[inside] = True
    return mask


def padded_box(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """The slices of the mask's bounding box grown by `pad` pixels (within the image)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (slice(max(rows[0] - pad, 0), rows[-1] + pad + 1), slice(max(cols[0] - pad, 0), cols[-1] + pad + 1))


def colour_parts(lab: np.ndarray, superpixels: np.ndarray, mask: np.ndarray,
                 thresholds: tuple[float, ...]) -> list[np.ndarray]:
    """Part masks of the cluster `mask`, cut where adjacent superpixels' mean colours differ by at least
    each threshold in turn (nothing for a threshold that leaves the cluster whole)."""
    from skimage import graph

    window = padded_box(mask, 0)
    inside = mask[window]
    outside = int(superpixels.max()) + 1
    labels = np.where(inside, superpixels[window], outside)
    rag = graph.rag_mean_color(lab[window], labels, mode="distance")
    if rag.has_node(outside):
        rag.remove_node(outside)
    masks = []
    for threshold in thresholds if rag.number_of_nodes() > 1 else ():
        cut = graph.cut_threshold(labels, rag.copy(), threshold, in_place=True)
        parts = np.unique(cut[inside])
        for part in parts if len(parts) > 1 else ():
            full = np.zeros(mask.shape, dtype=bool)
            full[window] = (cut == part) & inside
            masks.append(full)
    return masks


class RgbdProposer:
    """Support plane (RANSAC) + 3D clusters (DBSCAN) + colour cuts, on the image resized to `input_width`."""

    def __init__(self, config: RgbdConfig | None = None):
        self.config = config or RgbdConfig()

    def __call__(self, image: np.ndarray, *, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                 **context: Any) -> Proposals:
        import torch

        from ..masks import Proposals

        check_image(image)
        if depth is None or K is None:
            raise CnosError("the rgbd proposer needs depth and camera intrinsics: call it with depth= (float32 "
                            "HxW, mm, 0 = missing) and K= (3x3), e.g. "
                            "`cnos segment IMG --depth D.png --camera CAM.json`")
        depth, K = check_depth(image.shape, depth, K)
        config = self.config
        small = resize_to_width(image, min(config.input_width, image.shape[1]))
        scale = small.shape[1] / image.shape[1]
        if scale != 1.0:
            import cv2

            depth = cv2.resize(depth, small.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        K = K.copy()  # the pixel grid scaled about pixel centres
        K[:2, :2] *= scale
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        found, found_scores = self.propose(small, depth, K)
        if not found:
            return Proposals.empty(image.shape[:2])
        masks, scores = np.stack(found), np.asarray(found_scores, dtype=np.float32)
        kept = deduplicate(masks[:, ::DEDUPE_GRID_STEP, ::DEDUPE_GRID_STEP], scores, config.dedupe_iou,
                           config.max_proposals)
        return Proposals.from_small_masks(torch.from_numpy(masks[kept]), torch.from_numpy(scores[kept]),
                                          image.shape[:2])

    def propose(self, image: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Masks (at the resized resolution) and scores of the clusters and their colour parts."""
        import open3d as o3d
        from skimage.color import rgb2lab
        from skimage.segmentation import slic

        config = self.config
        valid = depth > 0
        if valid.sum() < 3 * config.cluster_min_points:
            return [], []
        rows, cols = np.nonzero(valid)
        z = depth[rows, cols].astype(np.float64)
        points = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        o3d.utility.random.seed(config.seed)
        every = max(1, len(points) // PLANE_FIT_POINTS)
        # probability 1: every iteration runs; Open3D's early stop depends on how its threads interleave, so the
        # plane (and every proposal) would differ from run to run
        plane, _ = cloud.uniform_down_sample(every).segment_plane(config.plane_distance, 3, config.plane_iterations,
                                                                  probability=1.0)
        normal, offset = np.asarray(plane[:3]), float(plane[3])
        side = 1.0 if offset >= 0 else -1.0  # heights are positive on the camera's side of the plane
        height = side * (points @ normal + offset) / np.linalg.norm(normal)
        standing = (height > config.min_height) & (height < config.max_height)
        if standing.sum() < config.cluster_min_points:
            return [], []
        eps = config.cluster_eps_px * float(np.median(z[standing])) / float(np.mean(K.diagonal()[:2]))
        standing_cloud = cloud.select_by_index(np.flatnonzero(standing))  # type: ignore[arg-type]  # pybind takes arrays
        cluster_ids = np.asarray(standing_cloud.cluster_dbscan(eps=eps, min_points=config.cluster_min_points))
        label_map = np.full(depth.shape, -1, dtype=np.int64)
        label_map[rows[standing], cols[standing]] = cluster_ids
        unassigned = ~valid
        unassigned[rows[standing], cols[standing]] = cluster_ids < 0
        support = valid.copy()
        support[rows[standing], cols[standing]] = False
        area = depth.size
        lab = rgb2lab(image)
        lab[..., 0] *= LIGHTNESS_WEIGHT
        superpixels = slic(image, n_segments=config.superpixels, compactness=config.compactness, start_label=0)
        standing_points = points[standing]
        masks, scores = [], []
        for cluster in range(int(cluster_ids.max()) + 1):
            members = standing_points[cluster_ids == cluster]
            if np.ptp(members, axis=0).max() > config.max_extent:
                continue
            clustered = label_map == cluster
            window = padded_box(clustered, config.hole_fill_px + 1)
            mask = np.zeros_like(clustered)
            mask[window] = fill_missing(clustered[window], unassigned[window], support[window], depth[window],
                                        config.hole_fill_px)
            if not config.min_area_fraction <= mask.sum() / area <= config.max_area_fraction:
                continue
            score = float(clustered.sum() / mask.sum())
            masks.append(mask)
            scores.append(score)
            for part in colour_parts(lab, superpixels, mask, config.split_thresholds):
                if part.sum() >= max(config.min_part_fraction * mask.sum(), config.min_area_fraction * area):
                    masks.append(part)
                    scores.append(config.part_score * score)
        return masks, scores


def build_rgbd_proposer(weights=None, device: str = "cpu", config: RgbdConfig | None = None) -> Proposer:
    """The depth proposer; `weights` and `device` are accepted for the registry and must be unset."""
    if weights is not None:
        raise CnosError(f"the rgbd proposer uses no weights, but got {weights}")
    return RgbdProposer(config or RgbdConfig())


SPEC = StageSpec(name="rgbd", build=build_rgbd_proposer, config=RgbdConfig, needs_depth=True)
