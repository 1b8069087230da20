"""Runtime figures on this machine: per-stage seconds per image, matching speed, peak memory vs proposals.

    python benchmarks/runtime.py [--image PATH] [--repeats 3] [--sam vit_b] [--sam2 hiera_t] [--device cpu]

1. Per stage (proposals, descriptors, matching) per image, medians over `--repeats`, with the `classical`
   proposer (and SAM with random weights when `--sam` names a model: its masks are then meaningless, its
   time is real) for `efficientnet_lite0` (shipped weights) and `dinov2_vits14` (random weights), against a
   bank of 10 objects x 42 views.
   SAM 2 (`--sam2`) likewise, random weights.
2. Crops + descriptors alone (`--only descriptors`): 32 masks, `dinov2_vits14` (random weights): the crops
   at 1 and 2 threads, the network in float32 at chunk 16 and 32, under `torch.compile` (after warm-up), and
   with `--half` (autocast: bf16 on CPU, fp16 + channels-last on CUDA), with its largest descriptor difference.
   Wall seconds with CPU-seconds and the load average beside them.
3. Matching alone: 200 proposals against 1,000 objects x 42 views (target <= 0.25 s on CPU).
4. Peak RSS of the stages after the proposer for 50 vs 500 proposals, each in its own subprocess
   (target: flat within 10 %). The proposals' own masks are listed apart: they are the proposer's output.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cnos_runtime.bank import Bank  # noqa: E402
from cnos_runtime.config import MatchingConfig, PreprocessConfig, Sam2Config, SamConfig  # noqa: E402
from cnos_runtime.descriptors import RANDOM_WEIGHTS, build_descriptor  # noqa: E402
from cnos_runtime.images import load_rgb  # noqa: E402
from cnos_runtime.memory import tune_memory  # noqa: E402
from cnos_runtime.preprocess import crop_regions  # noqa: E402
from cnos_runtime.proposals import Proposals, build_proposer  # noqa: E402
from cnos_runtime.scoring.matching import match  # noqa: E402
from cnos_runtime.segmenter import STAGES, Segmenter  # noqa: E402

DEFAULT_IMAGE = REPO.parent / "shared" / "data" / "real" / "cnos_demo" / "bba_sauce_rgb.png"
DESCRIPTOR_WEIGHTS = {"efficientnet_lite0": None, "dinov2_vits14": RANDOM_WEIGHTS}


def random_bank(descriptor, objects: int, views: int, seed: int = 0) -> Bank:
    """A bank of random unit descriptors with the metadata `cnos bank` would record for `descriptor`."""
    generator = torch.Generator().manual_seed(seed)
    descriptors = torch.randn(objects, views, descriptor.dim, generator=generator)
    descriptors = torch.nn.functional.normalize(descriptors, dim=-1)
    metadata = {"descriptor": descriptor.name, "weights_sha256": descriptor.weights_sha256,
                "input_size": descriptor.input_size, "descriptor_dim": descriptor.dim,
                "preprocess": asdict(PreprocessConfig())}
    return Bank(descriptors, list(range(1, objects + 1)), metadata)


def synthetic_image(height: int = 480, width: int = 640) -> np.ndarray:
    rng = np.random.default_rng(0)
    image = np.full((height, width, 3), 140.0) + rng.normal(0, 6, (height, width, 3))
    image[100:260, 80:240] = (200, 40, 40)
    image[250:420, 350:520] = (40, 70, 190)
    return np.clip(image, 0, 255).astype(np.uint8)


def stage_timings(image: np.ndarray, proposers: dict, repeats: int, device: str) -> None:
    print(f"\n## Per stage, per image ({image.shape[1]}x{image.shape[0]}), median of {repeats}, {device}")
    print(f"{'proposer':<16}{'descriptor':<20}{'proposals':>8}" + "".join(f"{s + ' s':>14}" for s in STAGES))
    for proposer_name, proposer in proposers.items():
        for name, weights in DESCRIPTOR_WEIGHTS.items():
            descriptor = build_descriptor(name, weights=weights, device=device)
            segmenter = Segmenter(random_bank(descriptor, 10, 42), proposer=proposer, descriptor=descriptor)
            segmenter.segment(image)  # warm-up
            runs, counts = [], []
            for _ in range(repeats):
                proposals = proposer(image)
                counts.append(len(proposals))
                runs.append(segmenter.segment(image).timings)
            medians = [statistics.median(run[stage] for run in runs) for stage in STAGES]
            print(f"{proposer_name:<16}{name:<20}{statistics.median(counts):>8.0f}"
                  + "".join(f"{value:>14.3f}" for value in medians))


def timed(fn, repeats: int) -> tuple[float, float, float, object]:
    """Median wall seconds, median CPU-seconds of this process, load average, and the last result."""
    walls, cpus = [], []
    for _ in range(repeats):
        cpu, start = time.process_time(), time.perf_counter()
        result = fn()
        synchronize()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), os.getloadavg()[0], result


def synchronize() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def descriptor_timings(image: np.ndarray, repeats: int, device: str) -> None:
    print(f"\n## Crops + descriptors, 32 masks, dinov2_vits14 (random weights), median of {repeats}, {device}")
    regions = random_proposals(32, *image.shape[:2]).regions
    threads = torch.get_num_threads()

    def row(label: str, fn) -> object:
        fn()  # warm-up
        wall, cpu, load, result = timed(fn, repeats)
        print(f"{label:<44}{wall:>8.3f} s{cpu:>9.2f} CPU-s   load {load:.1f}")
        return result

    for count in sorted({1, threads}):
        torch.set_num_threads(count)
        crops = row(f"crops, {count} thread{'s' if count > 1 else ''}",
                    lambda: crop_regions(image, regions.crops, regions.offsets.numpy()))
    torch.set_num_threads(threads)
    descriptor = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, device=device)
    reference = row("descriptors, float32, chunk 16", lambda: descriptor(crops))
    roofline(descriptor, crops, repeats)
    descriptor.chunk_size = 32
    row("descriptors, float32, chunk 32", lambda: descriptor(crops))
    descriptor.chunk_size = 16
    model = descriptor.model  # the descriptors call model.forward_features, so that is what is compiled
    model.forward_features = torch.compile(model.forward_features)
    compiled = row("descriptors, float32, torch.compile", lambda: descriptor(crops))
    del model.forward_features  # back to the eager method
    print(f"{'':<44}largest difference {float((compiled - reference).abs().max()):.1e}")
    descriptor.half = True
    half = row("descriptors, --half", lambda: descriptor(crops))
    print(f"{'':<44}largest difference {float((half - reference).abs().max()):.1e}, smallest cosine "
          f"{float((half * reference).sum(dim=1).min()):.5f}")


def roofline(descriptor, crops: torch.Tensor, repeats: int) -> None:
    """How close the float32 network runs to this CPU's matrix-multiply rate: the ceiling of any speed-up
    that keeps its outputs (the reference runs the same network, so crops + descriptors cannot beat it by
    more than this, whatever the crops cost)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        descriptor.model(crops[:1].to(descriptor.device))
    flops_per_crop = counter.get_total_flops()
    _, network_cpu, load, _ = timed(lambda: descriptor(crops), repeats)
    tokens = 16 * (descriptor.input_size // descriptor.patch_size) ** 2 + 16  # one chunk of 16 crops
    left, right = torch.randn(tokens, descriptor.dim), torch.randn(descriptor.dim, 4 * descriptor.dim)
    _, gemm_cpu, _, _ = timed(lambda: [left @ right for _ in range(10)], repeats)
    network_rate = flops_per_crop * len(crops) / network_cpu / 1e9
    gemm_rate = 2 * tokens * descriptor.dim * 4 * descriptor.dim * 10 / gemm_cpu / 1e9
    print(f"{'':<44}{flops_per_crop / 1e9:.1f} GFLOP per crop: {network_rate:.0f} GFLOP per CPU-s, "
          f"{network_rate / gemm_rate:.0%} of this CPU's float32 matrix multiply ({gemm_rate:.0f} GFLOP per "
          f"CPU-s, the MLP's shape), load {load:.1f}")


def matching_timings(repeats: int, device: str) -> None:
    print(f"\n## Matching 200 proposals x 1000 objects x 42 views, median of {repeats}, {device}")
    for dim in (384, 1024):
        generator = torch.Generator().manual_seed(0)
        bank = torch.randn(1000, 42, dim, generator=generator).to(device)
        query = torch.randn(200, dim, generator=generator).to(device)
        boxes = (torch.rand(200, 4, generator=generator) * 300).sort(dim=1).values[:, [0, 1, 2, 3]].to(device)
        for aggregation in ("mean_top_k", "mean", "median", "max"):
            config = MatchingConfig(aggregation=aggregation)
            match(query, bank, boxes, config)  # warm-up
            seconds = []
            for _ in range(repeats):
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                start = time.perf_counter()
                match(query, bank, boxes, config)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                seconds.append(time.perf_counter() - start)
            print(f"C={dim:<5} {aggregation:<11} {statistics.median(seconds):.3f} s (target <= 0.25 s)")


class FixedProposer:
    def __init__(self, proposals: Proposals):
        self.proposals = proposals

    def __call__(self, image, **context):
        return self.proposals


def random_proposals(count: int, height: int, width: int, seed: int = 0) -> Proposals:
    """`count` random rectangles, each at least 8 % of the image side (they pass the reference filter)."""
    rng = np.random.default_rng(seed)
    masks = torch.zeros(count, height, width, dtype=torch.bool)
    for mask in masks:
        h, w = rng.integers(height // 12, height // 2), rng.integers(width // 12, width // 2)
        y, x = rng.integers(0, height - h), rng.integers(0, width - w)
        mask[y:y + h, x:x + w] = True
    return Proposals.from_masks(masks, torch.ones(count))


def memory_child(count: int, descriptor_name: str) -> None:
    """(subprocess) Peak RSS while segmenting with `count` fixed proposals; prints one JSON line."""
    def status_mb(key: str) -> float:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
        raise RuntimeError(key)

    descriptor = build_descriptor(descriptor_name, weights=DESCRIPTOR_WEIGHTS[descriptor_name])
    image = synthetic_image()
    proposals = random_proposals(count, *image.shape[:2])
    segmenter = Segmenter(random_bank(descriptor, 100, 42), FixedProposer(proposals), descriptor)
    before = status_mb("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to the current RSS
    segmenter.segment(image)
    print(json.dumps({"proposals": count, "rss_before_mb": before, "peak_mb": status_mb("VmHWM"),
                      "masks_mb": sum(crop.numel() for crop in proposals.regions.crops) / 2**20}))


def memory_figures(descriptor_name: str) -> None:
    print(f"\n## Peak RSS of filter + crops + descriptors + matching, {descriptor_name}, 640x480, "
          "100 objects x 42 views (one subprocess each)")
    rows = []
    for count in (50, 500):
        output = subprocess.run([sys.executable, __file__, "--memory-child", str(count), "--descriptor",
                                 descriptor_name], check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(output.strip().splitlines()[-1]))
    for row in rows:
        print(f"{row['proposals']:>4} proposals: RSS before {row['rss_before_mb']:7.1f} MB (incl. masks "
              f"{row['masks_mb']:5.1f} MB), peak {row['peak_mb']:7.1f} MB, "
              f"growth during segment {row['peak_mb'] - row['rss_before_mb']:6.1f} MB")
    ratio = rows[1]["peak_mb"] / rows[0]["peak_mb"]
    without_masks = [row["peak_mb"] - row["masks_mb"] for row in rows]
    print(f"peak ratio 500 / 50: {ratio:.3f} with the proposal masks, "
          f"{without_masks[1] / without_masks[0]:.3f} without them (target <= 1.10)")


def main() -> int:
    tune_memory()  # as the `cnos` command does
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image", type=Path, default=DEFAULT_IMAGE, help="RGB image (default: the CNOS demo photo)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sam", choices=("vit_b", "vit_l", "vit_h"), help="also time SAM (random weights)")
    parser.add_argument("--sam2", choices=("hiera_t", "hiera_s", "hiera_b+", "hiera_l"),
                        help="also time SAM 2 (random weights)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--only", choices=("stages", "descriptors", "matching", "memory"), help="run one section")
    parser.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--descriptor", default="efficientnet_lite0", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child is not None:
        memory_child(args.memory_child, args.descriptor)
        return 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    if args.only in (None, "stages"):
        image = load_rgb(args.image) if args.image.is_file() else synthetic_image()
        proposers = {"classical": build_proposer("classical")}
        if args.sam:
            from segment_anything import sam_model_registry

            from cnos_runtime.proposals.sam import SamProposer

            sam = sam_model_registry[args.sam](checkpoint=None).to(args.device).eval()
            proposers[f"sam {args.sam} (random)"] = SamProposer(sam, SamConfig(model_type=args.sam))
        if args.sam2:
            from cnos_runtime.proposals.sam2 import Sam2Proposer, build_sam2_model

            proposers[f"sam2 {args.sam2} (random)"] = Sam2Proposer(build_sam2_model(args.sam2, args.device),
                                                                   Sam2Config(model_type=args.sam2))
        stage_timings(image, proposers, args.repeats, args.device)
    if args.only in (None, "descriptors"):
        image = load_rgb(args.image) if args.image.is_file() else synthetic_image()
        descriptor_timings(image, args.repeats, args.device)
    if args.only in (None, "matching"):
        matching_timings(max(args.repeats, 5), args.device)
    if args.only in (None, "memory"):
        for name in DESCRIPTOR_WEIGHTS:
            memory_figures(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
