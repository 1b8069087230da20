"""Overlay images: the confident detections drawn over the input in per-object colours, with contours, labels
sized to the image and a legend naming the objects; posed detections also get the outline of their posed
model's visible silhouette in white. The results file keeps every detection; only the
drawing is selective."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .atomic import write_bytes_atomic
from .config import OverlayConfig
from .errors import CnosError

MASK_OPACITY = 0.5
FONT = cv2.FONT_HERSHEY_SIMPLEX


def object_colour(obj_id: int) -> tuple[int, int, int]:
    """A stable RGB colour per object id (matplotlib's tab20 palette)."""
    from matplotlib import colormaps

    red, green, blue, _ = colormaps["tab20"](obj_id % 20)
    return int(red * 255), int(green * 255), int(blue * 255)


def text_scale(shape: tuple[int, ...]) -> float:
    """OpenCV font scale for an image of `shape`: 0.5 at 640 px on the long side, in proportion above,
    never under 0.35 (about 8 px high)."""
    return max(0.35, max(shape[:2]) / 1280)


def selected(detections, config: OverlayConfig = OverlayConfig()) -> np.ndarray:
    """Indices of the detections to draw (see OverlayConfig), lowest score first (so the best end on top)."""
    scores = detections.scores.cpu().numpy()
    order = np.argsort(-scores, kind="stable")
    if config.top_per_object is not None:
        candidates = detections.best_per_object(config.top_per_object)
    elif config.score_threshold is not None:
        candidates = order[scores[order] >= config.score_threshold]
    else:
        low, high = (scores.min(), scores.max()) if len(scores) else (0.0, 0.0)
        candidates = order[scores[order] >= low + config.relative_threshold * (high - low)]
    return uncovered(detections.regions, candidates, config.max_overlap)[::-1]


def uncovered(regions, order: np.ndarray, max_overlap: float) -> np.ndarray:
    """The indices of `order` (best first) whose mask lies at most `max_overlap` under the masks of the
    indices kept before it (MaskRegions `regions`, read from their crops)."""
    if len(order) == 0:
        return order
    taken = np.zeros(regions.size, bool)
    kept = []
    for index in order:
        crop, (x1, y1, x2, y2) = regions.crops[index].numpy(), regions.offsets[index].tolist()
        area = int(crop.sum())
        if area and (taken[y1:y2, x1:x2] & crop).sum() > max_overlap * area:
            continue
        taken[y1:y2, x1:x2] |= crop
        kept.append(index)
    return np.asarray(kept, dtype=np.int64)


def draw_overlay(image: np.ndarray, detections, names: dict[int, str] | None = None,
                 config: OverlayConfig = OverlayConfig()) -> np.ndarray:
    """uint8 HxWx3: each selected detection's mask tinted in its object's colour, outlined and labelled
    "obj_id score"; a legend in the emptiest corner maps colours to obj ids and `names` (the pack's)."""
    regions = detections.regions
    canvas = image.copy()
    order = selected(detections, config)
    for index in order:
        colour = np.array(object_colour(int(detections.obj_ids[index])), dtype=np.float32)
        x1, y1, x2, y2 = regions.offsets[index].tolist()
        window, mask = canvas[y1:y2, x1:x2], regions.crops[index].numpy()
        tinted = (1 - MASK_OPACITY) * window[mask].astype(np.float32) + MASK_OPACITY * colour
        window[mask] = tinted.round().clip(0, 255).astype(np.uint8)
    scale = text_scale(image.shape)
    thickness = max(1, round(scale * 2))
    for index in order:
        obj_id, score = int(detections.obj_ids[index]), float(detections.scores[index])
        colour = object_colour(obj_id)
        x1, y1 = regions.offsets[index, :2].tolist()
        contours, _ = cv2.findContours(regions.crops[index].numpy().astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE, offset=(x1, y1))
        cv2.drawContours(canvas, contours, -1, colour, thickness)
        if detections.poses is not None:
            draw_pose_outline(canvas, detections.poses[index], max(1, thickness // 2))
        x1, y1 = int(detections.boxes[index][0]), int(detections.boxes[index][1])
        draw_label(canvas, f"{obj_id} {score:.2f}", (x1, y1), colour, scale)
    drawn = sorted({int(detections.obj_ids[index]) for index in order})
    if drawn:
        entries = [(obj_id, f"{obj_id} {(names or {}).get(obj_id, f'obj {obj_id}')}") for obj_id in drawn]
        draw_legend(canvas, entries, scale, regions, order)
    return canvas


def draw_pose_outline(canvas: np.ndarray, estimate, thickness: int) -> None:
    """The outline of a pose estimate's rendered visible silhouette (`pose.refine.Verification`), in white."""
    window, silhouette = estimate.verification.window, estimate.verification.silhouette
    if window.step != 1 or not silhouette.any():
        return
    contours, _ = cv2.findContours(silhouette.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                   offset=(window.x0, window.y0))
    cv2.drawContours(canvas, contours, -1, (255, 255, 255), thickness, cv2.LINE_AA)


def draw_label(canvas: np.ndarray, text: str, corner: tuple[int, int], colour: tuple[int, int, int],
               scale: float) -> None:
    """Text on a filled box in `colour`, just above `corner` (inside the image)."""
    thickness = max(1, round(scale * 1.5))
    (width, height), baseline = cv2.getTextSize(text, FONT, scale, thickness)
    pad = max(1, round(height * 0.2))
    x = min(max(0, corner[0]), max(0, canvas.shape[1] - width - 2 * pad))
    y = max(height + baseline + 2 * pad, corner[1])
    cv2.rectangle(canvas, (x, y - height - baseline - 2 * pad), (x + width + 2 * pad, y), colour, thickness=-1)
    text_colour = (0, 0, 0) if sum(colour) > 382 else (255, 255, 255)
    cv2.putText(canvas, text, (x + pad, y - baseline - pad), FONT, scale, text_colour, thickness, cv2.LINE_AA)


def covered_pixels(regions, indices, top: int, left: int, height: int, width: int) -> int:
    """Pixels of the window (top, left, height, width) under any of the masks `indices` of `regions`
    (MaskRegions), read from their crops."""
    window = np.zeros((height, width), dtype=bool)
    for index in indices:
        crop, (x1, y1, x2, y2) = regions.crops[index], regions.offsets[index].tolist()
        ys, ye, xs, xe = max(y1, top), min(y2, top + height), max(x1, left), min(x2, left + width)
        if ys < ye and xs < xe:
            window[ys - top:ye - top, xs - left:xe - left] |= crop[ys - y1:ye - y1, xs - x1:xe - x1].numpy()
    return int(window.sum())


def draw_legend(canvas: np.ndarray, entries: list[tuple[int, str]], scale: float, regions, drawn) -> None:
    """A dark box with one row per object, a swatch in its colour and its text, in the image corner that
    hides the fewest pixels of the masks `drawn` (indices) of `regions` (MaskRegions)."""
    thickness = max(1, round(scale * 1.5))
    sizes = [cv2.getTextSize(text, FONT, scale, thickness) for _, text in entries]
    row = max(height + baseline for (_, height), baseline in sizes) + max(2, round(8 * scale))
    margin, swatch = max(2, round(8 * scale)), max(4, round(16 * scale))
    width = min(canvas.shape[1], 3 * margin + swatch + max(w for (w, _), _ in sizes))
    height = min(canvas.shape[0], margin + row * len(entries))
    corners = [(0, 0), (0, canvas.shape[1] - width), (canvas.shape[0] - height, 0),
               (canvas.shape[0] - height, canvas.shape[1] - width)]
    top, left = min(corners, key=lambda corner: covered_pixels(regions, drawn, *corner, height, width))
    box = canvas[top:top + height, left:left + width]
    box[:] = (box * 0.35).astype(np.uint8)
    for position, ((obj_id, text), ((_, text_height), _)) in enumerate(zip(entries, sizes, strict=True)):
        y = top + margin + position * row
        cv2.rectangle(canvas, (left + margin, y), (left + margin + swatch, y + swatch), object_colour(obj_id),
                      thickness=-1)
        cv2.putText(canvas, text, (left + 2 * margin + swatch, y + text_height), FONT, scale, (255, 255, 255),
                    thickness, cv2.LINE_AA)


def encode_overlay(image: np.ndarray, detections, names: dict[int, str] | None = None,
                   config: OverlayConfig = OverlayConfig(), source: str | Path = "image") -> bytes:
    """The overlay as PNG bytes; `source` names the image in the error."""
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(draw_overlay(image, detections, names, config),
                                                    cv2.COLOR_RGB2BGR))
    if not ok:
        raise CnosError(f"{source}: could not encode the overlay as PNG")
    return encoded.tobytes()


def save_overlay(path: str | Path, image: np.ndarray, detections, names: dict[int, str] | None = None,
                 config: OverlayConfig = OverlayConfig()) -> Path:
    """Write the overlay as PNG through a temporary sibling file renamed into place."""
    return write_bytes_atomic(path, encode_overlay(image, detections, names, config, path))
