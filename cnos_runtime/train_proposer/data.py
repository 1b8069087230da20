"""Training samples for the learned proposer from rendered BOP datasets: images, instance label maps, targets.

An image's instances are its `mask_visib` files (every rendered object is a target in the training specs).
A sample is one image, optionally with objects cut out of other images pasted on (copy-paste), cropped and
rescaled at random, then degraded like a real sensor (`augment.py`). Its targets at the network's stride 4:
the foreground fraction of each cell and the mean normalised interior distance (each instance's distance
transform over its maximum).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CnosError

STRIDE = 4


@dataclass
class LabelledImage:
    """An RGB image (uint8 HxWx3) and its instance labels (uint8 HxW, 0 = background, k = instance k)."""

    rgb: np.ndarray
    labels: np.ndarray


def image_records(roots: list[Path]) -> list[tuple[Path, Path, list[Path]]]:
    """(rgb file, scene folder, mask_visib files) of every image in the BOP datasets under `roots` whose
    render finished (render_info.json present), sorted."""
    records = []
    for root in roots:
        for info in sorted(Path(root).glob("**/render_info.json")):
            for scene in sorted(p for split in ("train_pbr", "test") for p in (info.parent / split).glob("*")):
                gt_file = scene / "scene_gt.json"
                if not gt_file.is_file():
                    continue
                gts = json.loads(gt_file.read_text())
                for im_id, instances in sorted(gts.items(), key=lambda item: int(item[0])):
                    rgb = next(iter(sorted((scene / "rgb").glob(f"{int(im_id):06d}.*"))), None)
                    if rgb is None:
                        raise CnosError(f"{scene}: no rgb file for image {im_id}")
                    masks = [scene / "mask_visib" / f"{int(im_id):06d}_{k:06d}.png" for k in range(len(instances))]
                    records.append((rgb, scene, masks))
    return records


def load_labelled(rgb_file: Path, mask_files: list[Path]) -> LabelledImage:
    """Read an image and merge its visible masks into one label map (they do not overlap)."""
    rgb = cv2.imread(str(rgb_file), cv2.IMREAD_COLOR)
    if rgb is None:
        raise CnosError(f"{rgb_file}: cannot read the image")
    labels = np.zeros(rgb.shape[:2], np.uint8)
    for index, mask_file in enumerate(mask_files, start=1):
        mask = cv2.imread(str(mask_file), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape != labels.shape:
            raise CnosError(f"{mask_file}: missing, unreadable or not the image's size")
        labels[mask > 127] = index
    return LabelledImage(rgb[..., ::-1].copy(), labels)


def copy_paste(base: LabelledImage, donors: list[LabelledImage], rng: np.random.Generator,
               max_objects: int = 4) -> LabelledImage:
    """Paste up to `max_objects` instances cut from `donors` (rescaled, at random places) over `base`."""
    rgb, labels = base.rgb.copy(), base.labels.copy()
    height, width = labels.shape
    for _ in range(int(rng.integers(1, max_objects + 1))):
        donor = donors[int(rng.integers(len(donors)))]
        ids = np.unique(donor.labels)
        ids = ids[ids > 0]
        if len(ids) == 0:
            continue
        mask = donor.labels == ids[int(rng.integers(len(ids)))]
        ys, xs = np.nonzero(mask)
        if len(ys) < 64:
            continue
        y1, y2, x1, x2 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        scale = rng.uniform(0.6, 1.4)
        h, w = max(2, int((y2 - y1) * scale)), max(2, int((x2 - x1) * scale))
        if h >= height or w >= width:
            continue
        patch = cv2.resize(donor.rgb[y1:y2, x1:x2], (w, h), interpolation=cv2.INTER_LINEAR)
        patch_mask = cv2.resize(mask[y1:y2, x1:x2].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        top, left = int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))
        new_id = int(labels.max()) + 1
        if new_id > 255:
            break
        region = (slice(top, top + h), slice(left, left + w))
        rgb[region][patch_mask] = patch[patch_mask]
        labels[region][patch_mask] = new_id
    return LabelledImage(rgb, labels)


def random_crop(image: LabelledImage, size: tuple[int, int], rng: np.random.Generator,
                zoom: tuple[float, float] = (1.0, 2.0)) -> LabelledImage:
    """A crop of `size` (H, W) after rescaling the image by a random zoom (at least enough to cover it)."""
    out_h, out_w = size
    height, width = image.labels.shape
    scale = max(rng.uniform(*zoom), out_h / height, out_w / width)
    new_w, new_h = max(out_w, round(width * scale)), max(out_h, round(height * scale))
    rgb = cv2.resize(image.rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(image.labels, (new_w, new_h), interpolation=cv2.INTER_NEAREST)
    top, left = int(rng.integers(0, new_h - out_h + 1)), int(rng.integers(0, new_w - out_w + 1))
    crop = (slice(top, top + out_h), slice(left, left + out_w))
    rgb, labels = rgb[crop], labels[crop]
    if rng.random() < 0.5:
        rgb, labels = rgb[:, ::-1], labels[:, ::-1]
    return LabelledImage(np.ascontiguousarray(rgb), np.ascontiguousarray(labels))


def interior_distance(labels: np.ndarray) -> np.ndarray:
    """Per pixel, the distance to its instance's border over that instance's largest (float32, 0 outside)."""
    distance = np.zeros(labels.shape, np.float32)
    for label in np.unique(labels):
        if label == 0:
            continue
        mask = (labels == label).astype(np.uint8)
        ys, xs = np.nonzero(mask)
        y1, y2, x1, x2 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        crop = np.pad(mask[y1:y2, x1:x2], 1)
        field = cv2.distanceTransform(crop, cv2.DIST_L2, 3)[1:-1, 1:-1]
        peak = float(field.max())
        if peak > 0:
            distance[y1:y2, x1:x2] = np.where(mask[y1:y2, x1:x2] > 0, field / peak, distance[y1:y2, x1:x2])
    return distance


def targets(labels: np.ndarray) -> np.ndarray:
    """float32 [2, H/4, W/4]: foreground fraction and mean interior distance per stride-4 cell."""
    height, width = labels.shape
    fields = np.stack([(labels > 0).astype(np.float32), interior_distance(labels)])
    return fields.reshape(2, height // STRIDE, STRIDE, width // STRIDE, STRIDE).mean(axis=(2, 4))
