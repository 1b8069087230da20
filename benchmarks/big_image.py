"""Peak memory on a huge image: one 48-megapixel (8000x6000) photo, 200 proposals, through the Segmenter, the
BOP results and the overlay, in a fresh process; with `--depth`, a 16-bit depth PNG of the image's size read as
`cnos segment --depth` reads it, and `--scoring sam6d` (SAM-6D's scores, with depth its geometric one).

The proposals come the way SAM's and FastSAM's do: masks at the proposer's 640-pixel width (random blobs here,
no weights needed) upsampled to the image by `Proposals.from_small_masks`. Descriptor: efficientnet_lite0
(shipped weights); the bank is random (10 objects x 42 views; with sam6d, random patches, rotations and points).
Usage: python benchmarks/big_image.py [--proposals 200] [--width 8000 --height 6000] [--depth] [--scoring sam6d]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import numpy as np, torch
from PIL import Image
sys.path.insert(0, "benchmarks")
from runtime import random_bank
from sam6d import sam6d_bank
from cnos_runtime.bop_io import read_depth
from cnos_runtime.config import MatchingConfig, Sam6dConfig, SegmenterConfig
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.memory import tune_memory
from cnos_runtime.overlay import save_overlay
from cnos_runtime.proposals import Proposals
from cnos_runtime.results import detection_entries, write_results_atomic
from cnos_runtime.segmenter import Segmenter

count, width, height, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
use_depth, scoring = sys.argv[5] == "depth", sys.argv[6]
tune_memory()
rng = np.random.default_rng(0)
image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
small_h = round(height * 640 / width)
small = torch.zeros(count, small_h, 640, dtype=torch.bool)
for mask in small:  # blobs of 2-25 % of the image side, as objects on a table
    h, w = (int(rng.integers(side // 50, side // 4)) for side in (small_h, 640))
    y, x = int(rng.integers(0, small_h - h)), int(rng.integers(0, 640 - w))
    mask[y:y + h, x:x + w] = torch.from_numpy(rng.random((h, w)) > 0.1)
context = {}
if use_depth:  # a table 600 mm away, seen by a camera of 60 degrees horizontal field of view
    depth_path = out / "depth.png"
    Image.fromarray(rng.integers(5500, 6500, (height, width), dtype=np.uint16)).save(depth_path, compress_level=1)
    focal = width / (2 * np.tan(np.radians(30)))
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    context = {"depth": read_depth(depth_path, 0.1), "K": K}
descriptor = build_descriptor("efficientnet_lite0")
if scoring == "sam6d":
    config = SegmenterConfig(matching=MatchingConfig(threshold=0.0), scoring="sam6d",
                             sam6d=Sam6dConfig(semantic_threshold=0.0))  # every proposal gets every score
    bank = sam6d_bank(descriptor, 10, 42)
else:
    config = SegmenterConfig(matching=MatchingConfig(threshold=0.0))  # keep up to 100 detections to write
    bank = random_bank(descriptor, 10, 42)
segmenter = Segmenter(bank, lambda image, **context: Proposals.from_small_masks(small, torch.rand(count),
                                                                                image.shape[:2]),
                      descriptor, config)
start, cpu = time.perf_counter(), time.process_time()
detections = segmenter.segment(image, **context)
write_results_atomic(out / "results.json", detection_entries(detections, 0, 0))
save_overlay(out / "overlay.png", image, detections)
print(json.dumps({"detections": len(detections), "seconds": time.perf_counter() - start,
                  "cpu_seconds": time.process_time() - cpu, "image_mb": image.nbytes / 2**20,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--proposals", type=int, default=200)
    parser.add_argument("--width", type=int, default=8000)
    parser.add_argument("--height", type=int, default=6000)
    parser.add_argument("--depth", action="store_true", help="segment with a depth map (read from a 16-bit PNG)")
    parser.add_argument("--scoring", choices=("cnos", "sam6d"), default="cnos")
    args = parser.parse_args()
    print(f"load average before: {', '.join(f'{load:.2f}' for load in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as out:
        result = subprocess.run([sys.executable, "-c", CHILD, str(args.proposals), str(args.width), str(args.height),
                                 out, "depth" if args.depth else "rgb", args.scoring], cwd=REPO,
                                env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True)
    if result.returncode != 0:
        print(result.stderr, file=sys.stderr)
        return 1
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    print(f"{args.width}x{args.height} image ({args.width * args.height / 1e6:.0f} MP), {args.proposals} proposals, "
          f"{'depth, ' if args.depth else ''}{args.scoring} scoring, {figures['detections']} detections written "
          f"with an overlay: peak RSS {figures['peak_rss_mb']:.0f} MB (the image alone {figures['image_mb']:.0f} MB), "
          f"{figures['seconds']:.1f} s wall, {figures['cpu_seconds']:.1f} CPU-seconds")
    print(f"load average after: {', '.join(f'{load:.2f}' for load in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
