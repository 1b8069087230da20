"""Render the learned proposer's training data: procedural objects on procedural tables, one scene spec each.

    python scripts/proposer_data.py --out DATA --scenes 60 --images 12 [--first 0] [--seed 0]

For scene k (seed + k): 6-14 procedural objects (scripts/proposer_meshes.py) as GLBs, a procedural table
texture and a `train_pbr` scene spec (random camera, lights, table, background, dense random placement) are
written to DATA/specs/scene_k/, then `cnos-render-scene` renders it into DATA/scenes/scene_k/ (BOP layout,
mask_visib per object). Every object is a target, so every object has its visible mask. Scenes already
rendered are skipped: the command resumes where it stopped. Nothing comes from an evaluation dataset.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from proposer_meshes import procedural_object, procedural_texture, random_colour  # noqa: E402

RENDER = Path(sys.executable).with_name("cnos-render-scene")


def _floats(values) -> str:
    return "[" + ", ".join(f"{float(v):.4f}" for v in values) + "]"


def scene_spec(rng: np.random.Generator, index: int, images: int, sizes: list[float],
               resolution: tuple[int, int], samples: int) -> str:
    """The TOML text of scene `index`, its objects obj_1.glb.. of max extents `sizes` (mm) beside it."""
    # Pack the objects' bounding discs (diameter = largest extent) at 20-35 % density.
    radius = max(120.0, math.sqrt(sum((s / 2 + 3) ** 2 for s in sizes) / rng.uniform(0.2, 0.35)))
    orientation = str(rng.choice(["stable", "stable", "random", "upright"]))
    background = random_colour(rng)
    lines = [
        f'name = "proposer_train_{index:04d}"', 'split = "train_pbr"', f"scene_id = {index}", f"seed = {index}",
        "", "[render]", f"images = {images}", f"resolution = [{resolution[0]}, {resolution[1]}]",
        f"samples = {samples}", "denoise = true", "amodal_masks = false",
        "", "[camera]", f"distance = {_floats(sorted(rng.uniform(300, 900, 2)))}",
        f"elevation = {_floats(sorted(rng.uniform(20, 88, 2)))}", "azimuth = [0.0, 360.0]",
        f"look_at_jitter = {rng.uniform(0, radius * 0.6):.1f}", f"look_at_height = {rng.uniform(0, 60):.1f}",
        f"fov = {rng.uniform(45, 65):.1f}",
        "", "[table]", "size = 4000.0", 'pattern = "texture"', 'texture = "table.png"',
        f"pattern_scale = {rng.uniform(1.0, 6.0):.2f}", f"roughness = {rng.uniform(0.2, 0.95):.2f}",
        f"background_color = {_floats(background)}",
        f"background_strength = {_floats(sorted(rng.uniform(0.05, 1.0, 2)))}",
        "", "[lighting]", f"count = [1, {int(rng.integers(2, 6))}]",
        f"energy = {_floats(sorted(rng.uniform(4, 80, 2)))}", "distance = [500.0, 2000.0]",
        "elevation = [20.0, 89.0]", "radius = [10.0, 500.0]", f"color_jitter = {rng.uniform(0, 0.4):.2f}",
        "", "[placement]", f"radius = {radius:.1f}", f'orientation = "{orientation}"',
        f"gap = {rng.choice([0.0, 0.0, rng.uniform(0, 30)]):.1f}", "rearrange_every = 1", "max_tries = 5000",
    ]
    for obj_id in range(1, len(sizes) + 1):
        lines += ["", "[[objects]]", f"obj_id = {obj_id}", f'model = "obj_{obj_id}.glb"', 'units = "m"']
    return "\n".join(lines) + "\n"


def write_scene(folder: Path, index: int, seed: int, images: int, resolution: tuple[int, int],
                samples: int) -> Path:
    """The objects, the table texture and spec.toml of scene `index` into `folder`; returns the spec."""
    rng = np.random.default_rng([seed, index])
    folder.mkdir(parents=True, exist_ok=True)
    count = int(rng.integers(6, 15))
    sizes = []
    for obj_id in range(1, count + 1):
        size = (25.0, 90.0) if rng.random() < 0.3 else (60.0, 220.0)
        mesh = procedural_object(rng, size)
        mesh.export(folder / f"obj_{obj_id}.glb")
        sizes.append(float(np.ptp(mesh.vertices, axis=0).max() * 1000))
    Image.fromarray(procedural_texture(rng, 1024, busy=rng.uniform(0.5, 1.0))).save(folder / "table.png")
    spec = folder / "spec.toml"
    spec.write_text(scene_spec(rng, index, images, sizes, resolution, samples))
    return spec


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--first", type=int, default=0, help="index of the first scene")
    parser.add_argument("--images", type=int, default=12, help="images per scene")
    parser.add_argument("--samples", type=int, default=12)
    parser.add_argument("--resolution", type=int, nargs=2, default=(320, 240))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for index in range(args.first, args.first + args.scenes):
        out = args.out / "scenes" / f"scene_{index:04d}"
        if (out / "render_info.json").is_file():
            continue
        spec_dir = args.out / "specs" / f"scene_{index:04d}"
        if spec_dir.exists():
            shutil.rmtree(spec_dir)
        spec = write_scene(spec_dir, index, args.seed, args.images, tuple(args.resolution), args.samples)
        result = subprocess.run([str(RENDER), str(spec), "--out", str(out)], check=False)
        if result.returncode == 130:
            return 130
        if result.returncode != 0:
            print(f"scene {index}: cnos-render-scene failed ({result.returncode}), skipped", file=sys.stderr)
        else:
            print(json.dumps({"scene": index, "out": str(out)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
