"""Train the learned proposer's objectness score on the training renders' own candidates.

Each training sample goes through the shipped network and the decoder at the proposer's own widths; every
candidate region's features (`proposals.objectness.FEATURES`) are paired with its IoU with the
best-matching ground-truth visible mask (at the maps' resolution). A sample is a training image (the
training split of `split_records`) or a 2x2 mosaic of four (objects at half the size, four times as many:
real photos such as LM-O's show smaller objects than the renders), with sensor effects drawn at random as
in training. The candidates are cached in OUT/candidates_{train,val}-DIGEST.npz (a rerun with the same
settings reuses them). A two-layer MLP (seeded, full-batch AdamW) learns the IoU (binary cross-entropy on the
soft target). On the validation images the decoded proposals (dedupe and cap as at inference) are scored
with the heuristic and with the learned score: mask AP50 and recall50 of each. OUT gets
proposer_objectness.safetensors and proposer_objectness.json (how it was made, the validation figures).
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..atomic import atomic_path
from ..errors import CnosError
from ..proposals.learned import LearnedConfig, LearnedProposer, Region, candidates, load_proposer_net, select
from ..proposals.objectness import FEATURES, Objectness
from .augment import sensor_augment
from .data import LabelledImage, load_labelled
from .evaluate import average_precision
from .train import _git_commit, split_records

WEIGHTS_NAME = "proposer_objectness"


@dataclass(frozen=True)
class ObjectnessConfig:
    """images / val_images: training / validation images used (0: all); mosaics: 2x2 mosaics of training
    images added; augment: draw sensor effects on the samples."""

    images: int = 0
    mosaics: int = 100  # 2x2 mosaics of random training images, besides the images
    val_images: int = 30
    val_every: int = 10
    hidden: int = 32
    steps: int = 1500
    lr: float = 1e-2
    weight_decay: float = 1e-4
    augment: bool = True
    seed: int = 0


def best_ious(regions: list[Region], labels: np.ndarray) -> np.ndarray:
    """IoU [N] of each region with its best-matching instance of the label map (0 = background)."""
    count = int(labels.max())
    gt_areas = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    ious = np.zeros(len(regions))
    if count == 0:
        return ious
    for index, region in enumerate(regions):
        under = labels[region.top:region.bottom, region.left:region.right][region.crop]
        inter = np.bincount(under, minlength=count + 1)[1:]
        ious[index] = float((inter / (region.area + gt_areas - inter)).max())
    return ious


def image_candidates(proposer: LearnedProposer, rgb: np.ndarray, labels: np.ndarray):
    """(candidate regions, their features [N, F], their best IoUs [N], the labels at the maps' size) of one
    labelled image."""
    maps, scales, largest = proposer.maps(rgb)
    regions = candidates(maps, largest, proposer.config, scales)
    shape = maps[0][0].shape
    small = cv2.resize(labels, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    features = np.stack([r.features for r in regions]) if regions else np.zeros((0, len(FEATURES)), np.float32)
    return regions, features, best_ious(regions, small), small


def mosaic(images: list[LabelledImage]) -> LabelledImage:
    """Four labelled images (resized to the first one's size) as one 2x2 mosaic, instances renumbered."""
    height, width = images[0].labels.shape
    rgb = np.zeros((2 * height, 2 * width, 3), np.uint8)
    labels = np.zeros((2 * height, 2 * width), np.uint8)
    offset = 0
    for index, image in enumerate(images):
        top, left = index // 2 * height, index % 2 * width
        rgb[top:top + height, left:left + width] = cv2.resize(image.rgb, (width, height))
        part = cv2.resize(image.labels, (width, height), interpolation=cv2.INTER_NEAREST)
        labels[top:top + height, left:left + width] = np.where(part > 0, part.astype(np.int64) + offset, 0)
        offset += int(part.max())
    if offset > 255:
        raise CnosError(f"mosaic: {offset} instances do not fit a uint8 label map")
    return LabelledImage(rgb, labels)


def collect(proposer: LearnedProposer, samples: list[list], rng: np.random.Generator, augment: bool, path: Path,
            keep_regions: bool = False) -> dict:
    """The candidates of `samples` (each a list of one image record, or four for a mosaic; cached in
    `path`); with `keep_regions`, also each sample's regions (not cached: the validation's proposals are
    decoded from them)."""
    if path.is_file() and not keep_regions:
        with np.load(path) as cached:
            return {key: cached[key] for key in cached.files}
    features, ious, image_ids, regions = [], [], [], []
    for index, sample in enumerate(tqdm(samples, desc=f"candidates ({path.stem})", unit="sample")):
        parts = [load_labelled(rgb_file, masks) for rgb_file, _, masks in sample]
        image = parts[0] if len(parts) == 1 else mosaic(parts)
        rgb = sensor_augment(image.rgb, rng) if augment else image.rgb
        found, f, iou, small = image_candidates(proposer, rgb, image.labels)
        features.append(f)
        ious.append(iou)
        image_ids.append(np.full(len(iou), index))
        if keep_regions:
            regions.append((found, small))
    data = {"features": np.concatenate(features).astype(np.float32), "ious": np.concatenate(ious),
            "images": np.concatenate(image_ids)}
    with atomic_path(path, suffix=".npz") as temp:
        with temp.open("wb") as handle:
            np.savez(handle, **data)
    if keep_regions:
        data["regions"] = regions
    return data


def fit(features: np.ndarray, ious: np.ndarray, config: ObjectnessConfig) -> Objectness:
    """The MLP fitted to the IoUs (BCE on the soft target), seeded."""
    torch.manual_seed(config.seed)
    mean, std = features.mean(axis=0), features.std(axis=0) + 1e-6
    x = torch.from_numpy((features - mean) / std).float()
    y = torch.from_numpy(ious).float()
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], config.hidden), torch.nn.ReLU(),
                              torch.nn.Linear(config.hidden, 1))
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    progress = tqdm(range(config.steps), desc="objectness", unit="step")
    for _ in progress:
        optimizer.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x)[:, 0], y)
        loss.backward()
        optimizer.step()
        progress.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
    first, second = net[0], net[2]
    return Objectness(mean.astype(np.float32), std.astype(np.float32), first.weight.detach().numpy(),
                      first.bias.detach().numpy(), second.weight.detach().numpy(), second.bias.detach().numpy())


def proposal_figures(regions: list, learned: LearnedConfig, model: Objectness | None) -> dict:
    """Mask AP50 and recall50 of the proposals decoded from each image's candidates, scored by `model` (or
    the heuristic)."""
    ious, scores, found, total = [], [], 0, 0
    for found_regions, labels in regions:
        copies = [replace(r) for r in found_regions]
        for region in copies:
            region.score = float(model(region.features[None])[0]) if model is not None else float(region.features[0])
        kept = select(copies, learned)
        ids = [k for k in np.unique(labels) if k > 0]
        iou = np.zeros((len(kept), len(ids)))
        for i, region in enumerate(kept):
            window = labels[region.top:region.bottom, region.left:region.right][region.crop]
            for j, k in enumerate(ids):
                inter = int((window == k).sum())
                iou[i, j] = inter / (region.area + int((labels == k).sum()) - inter)
        ious.append(iou)
        scores.append(np.array([r.score for r in kept]))
        found += int((iou.max(axis=0) >= 0.5).sum()) if iou.size else 0
        total += len(ids)
    return {"ap50": average_precision(ious, scores, 0.5), "recall50": found / max(total, 1)}


def train_objectness(roots: list[Path], out: Path, config: ObjectnessConfig, weights: Path | None = None) -> dict:
    """Collect, fit, validate and export into `out`; returns the validation figures."""
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    rng = np.random.default_rng(config.seed)
    split = split_records(roots, config.val_every)
    if not split.train:
        raise CnosError(f"{', '.join(map(str, roots))}: no rendered training images found")
    train_records = split.train if not config.images else [split.train[i] for i in np.linspace(
        0, len(split.train) - 1, min(config.images, len(split.train))).astype(int)]
    val_records = split.val[:config.val_images] if config.val_images else split.val
    net, digest = load_proposer_net(weights)
    learned = LearnedConfig()
    proposer = LearnedProposer(net, digest, learned)
    samples = [[record] for record in train_records] + [
        [split.train[i] for i in rng.choice(len(split.train), 4, replace=len(split.train) < 4)]
        for _ in range(config.mosaics)]
    print(f"{len(train_records)} training images and {config.mosaics} mosaics, {len(val_records)} validation "
          "images", file=sys.stderr)
    key = hashlib.sha256(json.dumps([digest, asdict(config), [str(r[0]) for s in samples for r in s]]).encode())
    train_data = collect(proposer, samples, rng, config.augment,
                         out / f"candidates_train-{key.hexdigest()[:8]}.npz")
    val_data = collect(proposer, [[record] for record in val_records], np.random.default_rng(config.seed + 1),
                       config.augment, out / "candidates_val.npz", keep_regions=True)
    model = fit(train_data["features"], train_data["ious"], config)
    with torch.no_grad():
        val_loss = float(torch.nn.functional.binary_cross_entropy(
            torch.from_numpy(model(val_data["features"])).double(), torch.from_numpy(val_data["ious"]).double()))
    heuristic, scored = (proposal_figures(val_data["regions"], learned, m) for m in (None, model))
    figures = {"val_bce": val_loss, "val_heuristic_ap50": heuristic["ap50"],
               "val_heuristic_recall50": heuristic["recall50"], "val_objectness_ap50": scored["ap50"],
               "val_objectness_recall50": scored["recall50"], "train_candidates": len(train_data["ious"]),
               "val_candidates": len(val_data["ious"])}
    export(model, out, {"command": " ".join(sys.argv), "commit": _git_commit(), "config": asdict(config),
                        "proposer_weights_sha256": digest, "features": list(FEATURES),
                        "train_images": len(train_records), "train_mosaics": config.mosaics,
                        "val_images": len(val_records), **figures})
    return figures


def export(model: Objectness, out: Path, info: dict) -> Path:
    """The model as safetensors (float32) and a JSON of how it was made beside it."""
    from safetensors.numpy import save_file

    from ..weights import sha256_file

    weights = out / f"{WEIGHTS_NAME}.safetensors"
    with atomic_path(weights, suffix=".safetensors") as temp:
        save_file({k: np.ascontiguousarray(v) for k, v in model.state().items()}, str(temp))
    info = {**info, "file": weights.name, "sha256": sha256_file(weights)}
    with atomic_path(out / f"{WEIGHTS_NAME}.json", suffix=".json") as temp:
        temp.write_text(json.dumps(info, indent=1) + "\n")
    return weights
