"""sam6d scoring figures on this machine: its overhead over cnos at 200 proposals, and peak RSS with a large bank.

    python benchmarks/sam6d.py [--repeats 3] [--device cpu] [--only overhead|memory] [--descriptors NAME ...]

1. Overhead: descriptor + matching seconds per image with `--scoring cnos` and `--scoring sam6d` (with depth),
   200 fixed proposals on a 640x480 image, against a 10 objects x 42 views bank, medians over `--repeats`,
   for efficientnet_lite0 (shipped weights) and dinov2_vits14 (random weights). The semantic threshold is 0
   for both, so all 200 proposals get every sam6d score (the worst case). Target: sam6d <= 1.30 x cnos.
2. Memory: a synthesised bank file of 100 objects x 42 views for dinov2_vitl14 (1024-d descriptors and
   256 fp16 patch descriptors per view, 2.2 GB), loaded and used to segment 200 proposals with sam6d in a
   subprocess. The descriptor is ViT-L/14 with random weights cut to 2 blocks (same widths, 12x less CPU
   time; its size is in "RSS before"). Peak RSS (VmHWM) against the bank's size shows it is not loaded whole.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.runtime import FixedProposer, random_bank, random_proposals, synthetic_image  # noqa: E402
from cnos_runtime.bank import BANK_FORMAT, Bank, load_bank, save_bank  # noqa: E402
from cnos_runtime.config import MatchingConfig, Sam6dConfig, SegmenterConfig  # noqa: E402
from cnos_runtime.descriptors import RANDOM_WEIGHTS, build_descriptor  # noqa: E402
from cnos_runtime.memory import tune_memory  # noqa: E402
from cnos_runtime.segmenter import Segmenter  # noqa: E402

DESCRIPTOR_WEIGHTS = {"efficientnet_lite0": None, "dinov2_vits14": RANDOM_WEIGHTS}
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def sam6d_bank(descriptor, objects: int, views: int, seed: int = 0) -> Bank:
    """random_bank plus random unit patch descriptors, full coverage, random rotations and box points."""
    bank = random_bank(descriptor, objects, views, seed)
    generator = torch.Generator().manual_seed(seed)
    cells = descriptor.patch_grid ** 2
    patches = torch.nn.functional.normalize(
        torch.randn(objects, views, cells, descriptor.patch_dim, generator=generator), dim=-1).half()
    rotations = torch.linalg.qr(torch.randn(objects, views, 3, 3, generator=generator)).Q
    points = (torch.rand(objects, 2048, 3, generator=generator) - 0.5) * 100.0
    return Bank(bank.descriptors, bank.obj_ids, {**bank.metadata, "version": 2}, rotations=rotations,
                model_points=points, patch_coverage=torch.ones(objects, views, cells).half(), patches=patches)


def scene_depth(height: int = 480, width: int = 640) -> np.ndarray:
    return np.random.default_rng(0).uniform(500.0, 700.0, (height, width)).astype(np.float32)


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def overhead(repeats: int, device: str, names: list[str]) -> None:
    image, depth = synthetic_image(), scene_depth()
    proposals = random_proposals(200, *image.shape[:2])
    matching = MatchingConfig(threshold=0.0)
    configs = {"cnos": SegmenterConfig(matching=matching),
               "sam6d": SegmenterConfig(matching=matching, scoring="sam6d", sam6d=Sam6dConfig(semantic_threshold=0.0))}
    print(f"\n## Descriptors + matching, 200 proposals, 640x480, 10 objects x 42 views, median of {repeats}, {device}")
    print(f"{'descriptor':<20}{'scoring':<8}{'descriptors s':>15}{'matching s':>12}{'total s':>10}{'CPU s':>8}"
          f"{'load avg':>10}")
    for name in names:
        descriptor = build_descriptor(name, weights=DESCRIPTOR_WEIGHTS[name], device=device)
        bank = sam6d_bank(descriptor, 10, 42)
        totals, cpu_totals = {}, {}
        for scoring, config in configs.items():
            segmenter = Segmenter(bank, FixedProposer(proposals), descriptor, config)
            kwargs = {"depth": depth, "K": K} if scoring == "sam6d" else {}
            segmenter.segment(image, **kwargs)  # warm-up
            runs = []
            for _ in range(repeats):
                cpu = cpu_seconds()
                timings = segmenter.segment(image, **kwargs).timings
                runs.append((timings["descriptors"], timings["matching"], cpu_seconds() - cpu))
            described, matched, cpu = (statistics.median(column) for column in zip(*runs, strict=True))
            totals[scoring], cpu_totals[scoring] = described + matched, cpu
            print(f"{name:<20}{scoring:<8}{described:>15.3f}{matched:>12.3f}{described + matched:>10.3f}"
                  f"{cpu:>8.1f}{os.getloadavg()[0]:>10.2f}")
        print(f"{name}: sam6d / cnos = {totals['sam6d'] / totals['cnos']:.3f} in wall time, "
              f"{cpu_totals['sam6d'] / cpu_totals['cnos']:.3f} in CPU time (target <= 1.30)")


def write_large_bank(path: Path, objects: int = 100, views: int = 42) -> None:
    """(subprocess) A dinov2_vitl14 sam6d bank of random values; patches are generated object by object into a
    memory-mapped file so this process never holds them whole."""
    descriptor = build_descriptor("dinov2_vitl14", weights=RANDOM_WEIGHTS, depth=2)
    cells = descriptor.patch_grid ** 2
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".raw") as raw:
        patches = np.memmap(raw.name, dtype=np.float16, mode="w+", shape=(objects, views, cells, descriptor.dim))
        generator = torch.Generator().manual_seed(1)
        for index in range(objects):
            patches[index] = torch.nn.functional.normalize(
                torch.randn(views, cells, descriptor.dim, generator=generator), dim=-1).half().numpy()
        patches.flush()
        base = random_bank(descriptor, objects, views)
        metadata = {**base.metadata, "format": BANK_FORMAT, "version": 2, "patch_size": descriptor.patch_size,
                    "patch_dim": descriptor.patch_dim, "model_points": {"count": 2048, "seed": 0, "sampler": "random"}}
        bank = Bank(base.descriptors, base.obj_ids, metadata,
                    rotations=torch.linalg.qr(torch.randn(objects, views, 3, 3, generator=generator)).Q,
                    model_points=(torch.rand(objects, 2048, 3, generator=generator) - 0.5) * 100.0,
                    patch_coverage=torch.ones(objects, views, cells).half(), patches=torch.from_numpy(patches))
        save_bank(bank, path)


def memory_child(path: Path) -> None:
    """(subprocess) Peak RSS while segmenting 200 proposals with sam6d against the bank at `path`."""
    def status_mb(key: str) -> float:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
        raise RuntimeError(key)

    descriptor = build_descriptor("dinov2_vitl14", weights=RANDOM_WEIGHTS, depth=2)
    image, depth = synthetic_image(), scene_depth()
    proposals = random_proposals(200, *image.shape[:2])
    start = time.perf_counter()
    bank = load_bank(path, expected_descriptor=descriptor)
    loaded = time.perf_counter() - start
    config = SegmenterConfig(matching=MatchingConfig(threshold=0.0), scoring="sam6d",
                             sam6d=Sam6dConfig(semantic_threshold=0.0))
    segmenter = Segmenter(bank, FixedProposer(proposals), descriptor, config)
    before = status_mb("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to the current RSS
    detections = segmenter.segment(image, depth=depth, K=K)
    print(json.dumps({"rss_before_mb": before, "peak_mb": status_mb("VmHWM"), "load_s": loaded,
                      "detections": len(detections), "timings": detections.timings,
                      "masks_mb": sum(crop.numel() for crop in proposals.regions.crops) / 2**20}))


def memory() -> None:
    print("\n## Peak RSS, sam6d, 200 proposals, 100 objects x 42 views dinov2_vitl14 bank (one subprocess)")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "vitl14_100.safetensors"
        subprocess.run([sys.executable, __file__, "--write-bank", str(path)], check=True)
        size_mb = path.stat().st_size / 2**20
        output = subprocess.run([sys.executable, __file__, "--memory-child", str(path)], check=True,
                                capture_output=True, text=True).stdout
        row = json.loads(output.strip().splitlines()[-1])
    timings = row["timings"]
    print(f"bank file {size_mb:.0f} MB; load_bank {row['load_s']:.2f} s; RSS before segment "
          f"{row['rss_before_mb']:.0f} MB (model, bank without patches, masks {row['masks_mb']:.0f} MB); "
          f"peak during segment {row['peak_mb']:.0f} MB (+{row['peak_mb'] - row['rss_before_mb']:.0f} MB); "
          f"{row['detections']} detections; descriptors {timings['descriptors']:.2f} s, "
          f"matching {timings['matching']:.2f} s; load average {os.getloadavg()[0]:.2f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--only", choices=("overhead", "memory"), help="run one section")
    parser.add_argument("--descriptors", nargs="+", choices=sorted(DESCRIPTOR_WEIGHTS),
                        default=list(DESCRIPTOR_WEIGHTS), help="descriptors timed in the overhead section")
    parser.add_argument("--write-bank", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--memory-child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    tune_memory()  # as the `cnos` command does
    if args.write_bank:
        write_large_bank(args.write_bank)
        return 0
    if args.memory_child:
        memory_child(args.memory_child)
        return 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    if args.only in (None, "overhead"):
        overhead(args.repeats, args.device, args.descriptors)
    if args.only in (None, "memory"):
        memory()
    return 0


if __name__ == "__main__":
    sys.exit(main())
