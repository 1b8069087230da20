"""The pose stage's outputs: R and t on each BOP results entry (`cnos segment --pose`), and the BOP'19 pose
rows made from those entries (`cnos infer-bop --pose` writes them with `pose_results.write_pose_results`)."""

from __future__ import annotations

import numpy as np

from ..pose_results import PoseRow


def add_pose_fields(entries: list[dict], detections) -> list[dict]:
    """Each entry of `detections` (in order) gets its pose: `R` (9 numbers, row-major, model to camera), `t`
    (mm), `pose_score` (the verification score) and `pose_time` (the image's pose stage, seconds)."""
    seconds = float(detections.timings.get("pose", 0.0))
    for entry, estimate in zip(entries, detections.poses, strict=True):
        entry.update(R=np.asarray(estimate.R, dtype=np.float64).ravel().tolist(),
                     t=np.asarray(estimate.t, dtype=np.float64).ravel().tolist(),
                     pose_score=float(estimate.score), pose_time=seconds)
    return entries


def pose_rows(entries: list[dict]) -> list[PoseRow]:
    """A BOP pose row for every entry with a pose: score = detection score x pose score; time = the image's
    segmentation time + its pose stage time."""
    return [PoseRow(entry["scene_id"], entry["image_id"], entry["category_id"],
                    float(entry["score"]) * float(entry["pose_score"]), np.reshape(entry["R"], (3, 3)),
                    np.asarray(entry["t"], dtype=np.float64), float(entry["time"]) + float(entry["pose_time"]))
            for entry in entries if "R" in entry]
