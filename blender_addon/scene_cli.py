"""cnos-render-scene: render a declarative scene spec (scenes/*.toml) into a BOP dataset with ground truth.

    cnos-render-scene scenes/tabletop.toml --out /tmp/tabletop [--images N] [--samples N] [--seed S]
    blender -b -P blender_addon/scene_cli.py -- scenes/tabletop.toml --out /tmp/tabletop

Ctrl-C stops it; the temporary folder is removed and any previous dataset at --out is left as it was.
"""

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cnos-render-scene", description=__doc__.splitlines()[0])
    parser.add_argument("spec", type=Path, help="scene spec (TOML), e.g. scenes/tabletop.toml")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to write (replaced atomically)")
    parser.add_argument("--images", type=int, help="number of images (default: the spec's render.images)")
    parser.add_argument("--samples", type=int, help="Cycles samples (default: the spec's render.samples)")
    parser.add_argument("--seed", type=int, help="random seed of placement, cameras and lights (default: the spec's)")
    return parser


def _progress_bar(total: int):
    """tqdm in a terminal; plain lines inside Blender's own Python, which has no tqdm."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="image", desc="render-scene")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .core.errors import OnboardingError
    from .core.scene_render import render_scene_steps
    from .core.scene_spec import load_scene_spec

    try:
        spec = load_scene_spec(args.spec).with_overrides(images=args.images, samples=args.samples, seed=args.seed)
        steps = render_scene_steps(spec, args.out)
        bar = _progress_bar(spec.render.images)
        try:
            while True:
                try:
                    step = next(steps)
                except StopIteration as stop:
                    out = stop.value
                    break
                if bar is not None:
                    bar.n = step.done
                    bar.set_postfix_str(step.message, refresh=True)
                else:
                    print(f"[{step.done}/{step.total}] {step.message}", flush=True)
        finally:
            steps.close()
            if bar is not None:
                bar.close()
    except OnboardingError as error:
        print(f"cnos-render-scene: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cnos-render-scene: stopped; nothing was written", file=sys.stderr)
        return 130
    print(f"wrote {spec.split} split of {spec.name} ({spec.render.images} images) to {out}")
    return 0


def _blender_argv() -> list[str]:
    """Arguments after '--' when run as `blender -b -P scene_cli.py -- ...`."""
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from blender_addon.scene_cli import main as package_main

    sys.exit(package_main(_blender_argv()))
