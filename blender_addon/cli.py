"""cnos-onboard: render template packs from CAD models, headless (bpy module or `blender -b -P cli.py -- ...`)."""

import argparse
import sys
from pathlib import Path

if not __package__:  # run by `blender -b -P blender_addon/cli.py`: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "blender_addon"

from .core.config import DEVICES, LIGHTINGS, UNITS, VIEW_COUNTS, OnboardConfig
from .core.disk import os_error
from .core.errors import InputError
from .core.interrupts import sigint_recorded
from .terminal import command_line_args, run_with_progress_bar

PROG = "cnos-onboard"


def build_parser() -> argparse.ArgumentParser:
    defaults = OnboardConfig()
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__)
    parser.add_argument("models", nargs="+", type=Path, help="model files (.ply .obj .gltf .glb .stl)")
    parser.add_argument("--out", required=True, type=Path, help="template pack folder to write or update")
    parser.add_argument("--obj-ids", nargs="+", type=int, help="obj id per model (default: after the pack's last)")
    parser.add_argument("--views", type=int, choices=sorted(VIEW_COUNTS), default=defaults.views)
    parser.add_argument("--samples", type=int, default=defaults.samples)
    parser.add_argument("--resolution", type=int, default=defaults.resolution)
    parser.add_argument("--units", choices=UNITS, default=defaults.units)
    parser.add_argument("--lighting", choices=LIGHTINGS, default=defaults.lighting)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--device", choices=DEVICES, default=defaults.device)
    parser.add_argument("--no-depth", action="store_true", help="skip the depth maps")
    parser.add_argument("--depth-png", action="store_true",
                        help="also write 16-bit PNG depth (mm / 0.1, BOP style) beside the EXR")
    parser.add_argument("--ray", nargs="?", const="local", metavar="auto|ADDRESS",
                        help="one Ray task per model: alone, a Ray runtime started here; auto or HOST:PORT, a cluster")
    parser.add_argument("--workers", type=int, help="models rendered at once with --ray (default: the cluster's CPUs)")
    parser.add_argument("--keep-going", action="store_true",
                        help="with --ray: commit the models that worked and list the ones that failed")
    return parser


def run(args) -> tuple[Path, list]:
    """Onboard with a progress bar; returns the pack and the (model, reason) left out by --keep-going."""
    config = OnboardConfig(views=args.views, samples=args.samples, resolution=args.resolution, units=args.units,
                           lighting=args.lighting, seed=args.seed, device=args.device, depth=not args.no_depth,
                           depth_png=args.depth_png)
    if args.ray is None:
        if args.keep_going or args.workers is not None:
            raise InputError("--keep-going and --workers need --ray")
        from .core.onboard import onboard_steps

        return run_with_progress_bar(onboard_steps(args.models, args.out, config, args.obj_ids), PROG, "view"), []
    from .core.onboard_ray import onboard_steps_ray

    steps = onboard_steps_ray(args.models, args.out, config, args.obj_ids, address=args.ray, workers=args.workers,
                              keep_going=args.keep_going)
    report = run_with_progress_bar(steps, PROG, "view")
    return report.pack, report.failures


def main(argv=None) -> int:
    args = build_parser().parse_args(command_line_args(argv))
    try:
        with sigint_recorded():
            pack, failures = run(args)
    except (InputError, ValueError) as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a full disk, say: the previous pack is untouched
        print(f"{PROG}: error: {os_error(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted, previous pack left unchanged", file=sys.stderr)
        return 130
    print(pack)
    for model, reason in failures:
        print(f"{PROG}: left out {model}: {reason}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
