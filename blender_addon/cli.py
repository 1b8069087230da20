"""cnos-onboard: render template packs from CAD models, headless (bpy module or `blender -b -P cli.py -- ...`)."""

import argparse
import contextlib
import os
import sys
from pathlib import Path

if not __package__:  # run by `blender -b -P blender_addon/cli.py`: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "blender_addon"

from .core.config import DEVICES, LIGHTINGS, UNITS, VIEW_COUNTS, OnboardConfig  # noqa: E402
from .core.errors import OnboardingError  # noqa: E402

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
    return parser


@contextlib.contextmanager
def _quiet_stdout():
    """Blender prints a line per render on stdout (fd 1): hide it while the progress bar runs on stderr."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "wb") as null:
        os.dup2(null.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _progress_bar(total: int):
    try:
        from tqdm import tqdm
    except ImportError:  # Blender's own Python has no tqdm
        return None
    return tqdm(total=total, unit="view", file=sys.stderr, dynamic_ncols=True)


def run(args) -> Path:
    from .core.onboard import onboard_steps

    config = OnboardConfig(views=args.views, samples=args.samples, resolution=args.resolution, units=args.units,
                           lighting=args.lighting, seed=args.seed, device=args.device, depth=not args.no_depth)
    steps = onboard_steps(args.models, args.out, config, obj_ids=args.obj_ids)
    bar = None
    try:
        with _quiet_stdout():
            while True:
                try:
                    step = next(steps)
                except StopIteration as finished:
                    return finished.value
                if bar is None:
                    bar = _progress_bar(step.total)
                if bar is not None and step.done > bar.n:
                    bar.update(step.done - bar.n)
                    bar.set_postfix_str(step.message, refresh=True)
                elif bar is not None:
                    bar.write(f"{PROG}: {step.message}", file=sys.stderr)
                elif step.done in (0, step.total):
                    print(f"{PROG}: {step.done}/{step.total} {step.message}", file=sys.stderr)
    finally:
        steps.close()
        if bar is not None:
            bar.close()


def _argv(argv):
    if argv is not None:
        return argv
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def main(argv=None) -> int:
    args = build_parser().parse_args(_argv(argv))
    try:
        pack = run(args)
    except (OnboardingError, ValueError) as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted, previous pack left unchanged", file=sys.stderr)
        return 130
    print(pack)
    return 0


if __name__ == "__main__":
    sys.exit(main())
