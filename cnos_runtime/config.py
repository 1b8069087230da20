"""Typed configurations of the segmentation pipeline with the CNOS reference defaults: crops, proposers,
matching and the Segmenter, one dataclass per concern (docs/architecture.md).

Also the configuration of template packs made from train_pbr (`PbrTemplateConfig`, here so that the CLI's
parser imports no OpenCV); the evaluation keeps its beside its code (`evaluation.EvaluationConfig`,
bop_toolkit's settings).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from .errors import CnosError

TEMPLATE_BACKGROUNDS = ("black",)
QUERY_BACKGROUNDS = ("mask_after_norm", "black")
GEOMETRIES = ("cnos", "exact")


@dataclass(frozen=True)
class PreprocessConfig:
    """How mask crops become descriptor inputs.

    size: side of the square network input (224 in CNOS).
    template_background: "black" = template pixels outside the mask are 0 before ImageNet normalisation
        (the reference; templates are rendered over black anyway).
    query_background: "mask_after_norm" = the reference CNOS behaviour, the normalised crop is multiplied by
        the mask so background is 0 in normalised space; "black" = background set to black before
        normalisation, the same as templates (symmetric alternative).
    geometry: "cnos" = the reference code's boxes, float32 scale and floored sizes, and its image round
        trip (identical scores); "exact" = tight boxes, longest side exactly `size` (see preprocess.py).
    """

    size: int = 224
    template_background: str = "black"
    query_background: str = "mask_after_norm"
    geometry: str = "cnos"

    def __post_init__(self) -> None:
        if self.size < 1:
            raise CnosError(f"PreprocessConfig.size must be positive, got {self.size}")
        if self.template_background not in TEMPLATE_BACKGROUNDS:
            raise CnosError(
                f"PreprocessConfig.template_background must be one of {TEMPLATE_BACKGROUNDS}, "
                f"got {self.template_background!r}"
            )
        if self.query_background not in QUERY_BACKGROUNDS:
            raise CnosError(
                f"PreprocessConfig.query_background must be one of {QUERY_BACKGROUNDS}, "
                f"got {self.query_background!r}"
            )
        if self.geometry not in GEOMETRIES:
            raise CnosError(f"PreprocessConfig.geometry must be one of {GEOMETRIES}, got {self.geometry!r}")


AGGREGATIONS = ("mean", "median", "max", "mean_top_k")
SAM_MODEL_TYPES = ("vit_h", "vit_l", "vit_b")


@dataclass(frozen=True)
class MatchingConfig:
    """CNOS matching: view aggregation, confidence threshold, top N, per-object box NMS IoU."""

    aggregation: str = "mean_top_k"
    top_k: int = 5
    threshold: float = 0.15
    max_detections: int = 100
    nms_iou: float = 0.25

    def __post_init__(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise CnosError(f"MatchingConfig.aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")
        if self.top_k < 1 or self.max_detections < 1:
            raise CnosError(f"MatchingConfig.top_k and max_detections must be >= 1, got {self.top_k}, "
                             f"{self.max_detections}")
        if not 0.0 <= self.nms_iou <= 1.0:
            raise CnosError(f"MatchingConfig.nms_iou must be in [0, 1], got {self.nms_iou}")


@dataclass(frozen=True)
class ProposalFilterConfig:
    """The reference filter: drop a proposal whose box area <= side_fraction^2 or mask area <= fraction of
    the image."""

    min_box_side_fraction: float = 0.05
    min_mask_area_fraction: float = 3e-4


@dataclass(frozen=True)
class MaskGeneratorConfig:
    """The settings that segment-anything's and sam2's automatic mask generators share, at the CNOS values:
    a 32x32 point grid, batches of 64 points, the IoU and stability thresholds, box NMS, on the image resized
    to width 640. Every field but `input_width` (and a subclass's `model_type`) goes to the generator."""

    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    stability_score_thresh: float = 0.97
    box_nms_thresh: float = 0.7
    min_mask_region_area: int = 0
    crop_n_layers: int = 0
    input_width: int = 640

    def generator_options(self) -> dict:
        """The generator's keyword arguments."""
        return {item.name: getattr(self, item.name) for item in fields(self)
                if item.name not in ("input_width", "model_type")}


@dataclass(frozen=True)
class SamConfig(MaskGeneratorConfig):
    """segment-anything's automatic mask generator (ViT-H / L / B) with the CNOS settings."""

    model_type: str = "vit_h"

    def __post_init__(self) -> None:
        if self.model_type not in SAM_MODEL_TYPES:
            raise CnosError(f"SamConfig.model_type must be one of {SAM_MODEL_TYPES}, got {self.model_type!r}")


SAM2_MODEL_TYPES = ("hiera_t", "hiera_s", "hiera_b+", "hiera_l")


@dataclass(frozen=True)
class Sam2Config(MaskGeneratorConfig):
    """sam2's automatic mask generator (SAM 2.1 hiera tiny / small / base+ / large) with the CNOS SAM settings.
    SAM 2 has no CNOS setting of its own: `use_m2m` (mask-to-mask refinement) stays off and `multimask_output`
    on, the sam2 defaults, and the model is built with sam2's own post-processing (`apply_postprocessing`)."""

    model_type: str = "hiera_l"
    use_m2m: bool = False

    def __post_init__(self) -> None:
        if self.model_type not in SAM2_MODEL_TYPES:
            raise CnosError(f"Sam2Config.model_type must be one of {SAM2_MODEL_TYPES}, got {self.model_type!r}")


@dataclass(frozen=True)
class FastSamConfig:
    """FastSAM-x through ultralytics with the CNOS settings (conf 0.25 is the reference code's effective value).

    trust_checkpoint: load a `.pt` whose sha256 is not an official FastSAM release (ultralytics unpickles it,
        which runs any code it holds); off by default.
    """

    imgsz: int = 640
    iou: float = 0.9
    conf: float = 0.25
    max_det: int = 200
    retina_masks: bool = True
    trust_checkpoint: bool = False


@dataclass(frozen=True)
class ClassicalConfig:
    """Weight-free proposals: Felzenszwalb superpixels at several scales, grouped selective-search style.

    input_width: the image is resized to this width first (`--classical-width`; smaller ones are enlarged).
    scales: Felzenszwalb `scale` values (larger = bigger segments); sigma: its Gaussian pre-smoothing.
    min_segment_fraction: smallest superpixel, as a fraction of the (resized) image area.
    min_area_fraction: regions smaller than this fraction of the image are not proposed.
    max_area_fraction: regions bigger than this fraction of the image are not proposed (background, table).
    min_fill: regions covering less of their box than this are not proposed (the thin rings of blended
        colour that Felzenszwalb leaves along strong edges).
    dedupe_iou: a region whose mask IoU with a better one reaches this is dropped.
    """

    input_width: int = 640
    scales: tuple[float, ...] = (100.0, 300.0, 1000.0)
    sigma: float = 0.8
    min_segment_fraction: float = 2e-4
    min_area_fraction: float = 1e-3
    max_area_fraction: float = 0.5
    min_fill: float = 0.2
    max_proposals: int = 200
    dedupe_iou: float = 0.85

    def __post_init__(self) -> None:
        if self.input_width < 16:
            raise CnosError(f"ClassicalConfig.input_width must be >= 16, got {self.input_width}")


@dataclass(frozen=True)
class Sam6dConfig:
    """SAM-6D's ISM scoring (its `configs/model/ISM_sam.yaml` and `descriptor_model/dinov2.yaml`).

    semantic_threshold: proposals whose semantic score (CNOS's, aggregated as `MatchingConfig`) is not above
        this are dropped before the other scores (SAM-6D's `confidence_thresh` 0.2; cnos uses 0.15).
    patch_coverage: a patch is valid when its mask covers more than this share of it (`validpatch_thresh`;
        at least this share when not `exact`).
    visible_threshold: a template patch counts as visible when its best match is above this (`visible_thred`).
    exact: SAM-6D's own numbers (`--scoring sam6d`); False: the project's choices (`--scoring sam6d+`), listed
        in scoring/scores.py. Both keep one SAM-6D bug fixed (see there).
    """

    semantic_threshold: float = 0.2
    patch_coverage: float = 0.5
    visible_threshold: float = 0.5
    exact: bool = True

    def __post_init__(self) -> None:
        for name in ("semantic_threshold", "patch_coverage", "visible_threshold"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise CnosError(f"Sam6dConfig.{name} must be in [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class RgbdConfig:
    """Weight-free proposals from depth: support plane removed, the rest clustered in 3D, split by colour.

    input_width: the image and depth are resized (depth by nearest neighbour) to this width first.
    plane_distance: RANSAC inlier distance (mm) when fitting the support plane; plane_iterations its trials.
    min_height: points closer than this (mm) to the plane, or beyond it, are support or background.
    max_height: points higher than this (mm) above the plane are not objects (walls, the camera rig).
    cluster_eps_px: DBSCAN neighbourhood, in pixel footprints at the points' median depth (mm = px * z / f),
        so that the same setting works for any resolution and distance; cluster_min_points: DBSCAN's core size.
    min_area_fraction / max_area_fraction: clusters and parts outside this share of the image are dropped.
    max_extent: clusters wider than this (mm, the largest side of their box in 3D) are scenery, not objects.
    hole_fill_px: missing-depth pixels within this many pixels of a mask join it; enclosed holes whose
        pixels mostly lack depth are filled whatever their size.
    superpixels: SLIC superpixels in the whole (resized) image; compactness as skimage's slic.
    split_thresholds: a cluster is also cut where adjacent superpixels differ by at least this mean CIELAB
        distance (lightness counted at half weight, so shading alone rarely cuts); one cut per threshold.
    min_part_fraction: a part is proposed only if it covers at least this share of its cluster.
    part_score: the score of a part, relative to the whole cluster's (whole clusters come first).
    dedupe_iou: a proposal whose mask IoU with a better one reaches this is dropped.
    seed: seeds Open3D's RANSAC, so that the same input gives the same proposals.
    """

    input_width: int = 320
    plane_distance: float = 8.0
    plane_iterations: int = 500
    min_height: float = 8.0
    max_height: float = 500.0
    cluster_eps_px: float = 3.0
    cluster_min_points: int = 10
    min_area_fraction: float = 1e-3
    max_area_fraction: float = 0.5
    max_extent: float = 600.0
    hole_fill_px: int = 3
    superpixels: int = 400
    compactness: float = 10.0
    split_thresholds: tuple[float, ...] = (12.0, 24.0)
    min_part_fraction: float = 0.1
    part_score: float = 0.5
    max_proposals: int = 200
    dedupe_iou: float = 0.85
    seed: int = 0

    def __post_init__(self) -> None:
        if self.input_width < 16 or self.cluster_min_points < 1 or self.max_proposals < 1:
            raise CnosError(f"RgbdConfig: input_width >= 16, cluster_min_points and max_proposals >= 1, got "
                             f"{self.input_width}, {self.cluster_min_points}, {self.max_proposals}")
        if not 0.0 < self.min_height < self.max_height or self.plane_distance <= 0 or self.cluster_eps_px <= 0:
            raise CnosError("RgbdConfig: needs plane_distance > 0, 0 < min_height < max_height, cluster_eps_px > 0")


@dataclass(frozen=True)
class SegmenterConfig:
    """The runtime pipeline after the proposer: proposal filter, descriptors `proposal_chunk` crops at a time
    (bounded memory), matching, then scoring. The crops follow the bank's PreprocessConfig, so none is set here.

    scoring: "cnos" (the semantic score, thresholded by `matching.threshold`) or "sam6d" (SAM-6D's scores,
        see `Sam6dConfig`, exact or with the project's choices; its semantic threshold replaces
        `matching.threshold`).
    """

    matching: MatchingConfig = MatchingConfig()
    proposal_filter: ProposalFilterConfig = ProposalFilterConfig()
    proposal_chunk: int = 64
    scoring: str = "cnos"
    sam6d: Sam6dConfig = Sam6dConfig()

    def __post_init__(self) -> None:
        from .scoring import SCORERS

        if self.scoring not in SCORERS:
            raise CnosError(f"SegmenterConfig.scoring must be one of {tuple(SCORERS)}, got {self.scoring!r}")


def segmenter_config(scoring: str = "cnos", threshold: float | None = None, aggregation: str = "mean_top_k",
                     max_detections: int = 100) -> SegmenterConfig:
    """The SegmenterConfig of the CLI options; `threshold` is the semantic threshold of the scoring chosen
    (None: 0.15 for cnos, 0.2 for sam6d and sam6d+); "sam6d+" scores with `Sam6dConfig(exact=False)`."""
    if scoring in ("sam6d", "sam6d+"):
        exact = scoring == "sam6d"
        sam6d = Sam6dConfig(exact=exact) if threshold is None else Sam6dConfig(semantic_threshold=threshold,
                                                                                exact=exact)
        return SegmenterConfig(matching=MatchingConfig(aggregation=aggregation, max_detections=max_detections),
                               scoring=scoring, sam6d=sam6d)
    threshold = MatchingConfig().threshold if threshold is None else threshold
    return SegmenterConfig(matching=MatchingConfig(aggregation=aggregation, threshold=threshold,
                                                   max_detections=max_detections), scoring=scoring)


@dataclass(frozen=True)
class PbrTemplateConfig:
    """Views per object (an icosphere vertex count), the visibility a template needs, and the crop."""

    views: int = 42
    min_visib_fract: float = 0.8
    resolution: int = 256  # templates are resolution x resolution, like the add-on's renders
    margin: float = 0.1  # the square crop's side is (1 + margin) x the mask box's longer side


@dataclass(frozen=True)
class OverlayConfig:
    """Which detections an overlay draws (the results file keeps them all).

    By default, those in the upper part of the image's score range: a score of at least
    low + `relative_threshold` x (high - low), low and high being the image's lowest and highest detection
    scores. That suits every descriptor and scoring, whatever the range its scores fall in. `score_threshold`
    draws those at or above a fixed score instead, and `top_per_object` the best N of each object whatever
    their score. In every case a detection whose mask lies more than `max_overlap` under better detections
    already drawn is left out, so one region carries one label.
    """

    relative_threshold: float = 0.5
    score_threshold: float | None = None
    top_per_object: int | None = None
    max_overlap: float = 0.5

    def __post_init__(self) -> None:
        for name in ("relative_threshold", "max_overlap"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise CnosError(f"OverlayConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.score_threshold is not None and self.top_per_object is not None:
            raise CnosError("OverlayConfig: give score_threshold or top_per_object, not both")
        if self.top_per_object is not None and self.top_per_object < 1:
            raise CnosError(f"OverlayConfig.top_per_object must be >= 1, got {self.top_per_object}")
