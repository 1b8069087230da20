"""`cnos` command line: one subcommand per module in `cnos_runtime.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys

from .memory import tune_memory

# Subcommand name -> module in cnos_runtime.commands exposing add_arguments(parser) and run(args) -> int.
COMMANDS = {
    "bank": "bank",
    "segment": "segment",
    "pbr-templates": "pbr_templates",
    "infer-bop": "infer_bop",
    "eval": "evaluate",
    "eval-pose": "eval_pose",
    "train-proposer": "train_proposer",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cnos", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"cnos_runtime.commands.{module_name}")
        sub = subparsers.add_parser(name, help=module.__doc__.strip().splitlines()[0])
        module.add_arguments(sub)
        sub.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    tune_memory()  # bounded peak memory, huge-page tensors (cnos_runtime/memory.py)
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("cnos: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # one-line reason for the user; --verbose shows the trace
        if getattr(args, "verbose", False):
            raise
        print(f"cnos {args.command}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
