"""cnos-render-scene: render a declarative scene spec (scenes/*.toml) into a BOP dataset with ground truth.

    cnos-render-scene scenes/tabletop.toml --out /tmp/tabletop [--images N] [--samples N] [--seed S]
    blender -b -P blender_addon/scenes/cli.py -- scenes/tabletop.toml --out /tmp/tabletop

Ctrl-C stops it; the temporary folder is removed and any previous dataset at --out is left as it was.
"""

import argparse
import sys
from pathlib import Path

if not __package__:  # run by `blender -b -P blender_addon/scenes/cli.py`: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    __package__ = "blender_addon.scenes"

from ..core.disk import os_error
from ..core.errors import InputError
from ..core.interrupts import sigint_recorded
from ..terminal import command_line_args, run_with_progress_bar

PROG = "cnos-render-scene"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("spec", type=Path, help="scene spec (TOML), e.g. scenes/tabletop.toml")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to write (replaced atomically)")
    parser.add_argument("--images", type=int, help="number of images (default: the spec's render.images)")
    parser.add_argument("--samples", type=int, help="Cycles samples (default: the spec's render.samples)")
    parser.add_argument("--seed", type=int, help="seed of placement, cameras and lights (default: the spec's)")
    parser.add_argument("--ray", nargs="?", const="local", metavar="auto|ADDRESS",
                        help="split the images over Ray tasks: alone, a Ray runtime started here; auto or HOST:PORT")
    parser.add_argument("--workers", type=int, help="Ray tasks (default: the cluster's CPUs)")
    return parser


def run(args) -> tuple[Path, object]:
    """Render the dataset with a progress bar; returns its path and the spec used."""
    from .render import render_scene_steps
    from .spec import load_scene_spec

    spec = load_scene_spec(args.spec).with_overrides(images=args.images, samples=args.samples, seed=args.seed)
    if args.ray is None:
        if args.workers is not None:
            raise InputError("--workers needs --ray")
        return run_with_progress_bar(render_scene_steps(spec, args.out), PROG, "image"), spec
    from .ray import render_scene_steps_ray

    steps = render_scene_steps_ray(spec, args.out, address=args.ray, workers=args.workers)
    return run_with_progress_bar(steps, PROG, "image"), spec


def main(argv=None) -> int:
    args = build_parser().parse_args(command_line_args(argv))
    try:
        with sigint_recorded():
            out, spec = run(args)
    except InputError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a full disk, say: the previous dataset is untouched
        print(f"{PROG}: error: {os_error(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted, previous dataset left unchanged", file=sys.stderr)
        return 130
    print(f"{out} ({spec.split} split, {spec.render.images} images of {spec.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
