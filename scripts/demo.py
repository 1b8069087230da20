"""The whole CNOS chain, offline: onboard the shipped assets, render a tabletop scene, bank, segment, evaluate.

Each step is one of the project's commands, printed before it runs, so the demo doubles as a recipe.
It segments with the best chain that needs no downloaded weights: depth-based `rgbd` proposals, the bundled
EfficientNet-Lite0 descriptor and SAM-6D's scoring (the rendered scene has depth). With
`--descriptor dinov2_vitl14 --proposals sam --scoring cnos` it runs the paper's models (their weights must be
in the cache, or downloadable).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def run(command: list[str]) -> None:
    print("\n$ " + shlex.join(command), flush=True)
    subprocess.run(command, check=True)


def spec_objects(spec: Path) -> list[tuple[int, Path]]:
    """(obj_id, model path) of the spec's onboardable objects; distractors are not onboarded."""
    with spec.open("rb") as file:
        objects = tomllib.load(file)["objects"]
    return [(entry["obj_id"], (spec.parent / entry["model"]).resolve()) for entry in objects]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "demo_out")
    parser.add_argument("--spec", type=Path, default=REPO_ROOT / "scenes" / "tabletop.toml")
    parser.add_argument("--images", type=int, default=3)
    parser.add_argument("--scene-samples", type=int, default=32)
    parser.add_argument("--views", type=int, default=42)
    parser.add_argument("--descriptor", default="efficientnet_lite0")
    parser.add_argument("--proposals", default="rgbd", help="proposer (see `cnos infer-bop --help`)")
    parser.add_argument("--scoring", default="sam6d", help="scoring (see `cnos infer-bop --help`)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)

    out = args.out.resolve()
    dataset, pack, bank = out / "tabletop", out / "pack", out / f"bank_{args.descriptor}.safetensors"
    results_dir, vis_dir = out / "results", out / "overlays"
    method = f"demo-{args.descriptor.replace('_', '')}-{args.proposals}-{args.scoring}"
    objects = spec_objects(args.spec)

    run([str(BIN / "cnos-onboard"), *[str(model) for _, model in objects],
         "--obj-ids", *[str(obj_id) for obj_id, _ in objects], "--views", str(args.views), "--out", str(pack)])
    run([str(BIN / "cnos-render-scene"), str(args.spec), "--out", str(dataset),
         "--images", str(args.images), "--samples", str(args.scene_samples)])
    run([str(BIN / "cnos"), "bank", str(pack), "--descriptor", args.descriptor, "--device", args.device,
         "--out", str(bank)])
    run([str(BIN / "cnos"), "infer-bop", str(dataset), "--bank", str(bank), "--proposals", args.proposals,
         "--scoring", args.scoring, "--method", method, "--device", args.device, "--out", str(results_dir),
         "--vis", str(vis_dir)])
    results = results_dir / f"{method}_{dataset.name}-test.json"
    run([str(BIN / "cnos"), "eval", str(results), "--dataset", str(dataset)])

    print("\nDone. Look at:")
    print(f"  template contact sheets  {pack}/templates/*/contact_sheet.png")
    print(f"  rendered test images     {dataset}/test/000001/rgb/")
    print(f"  detection overlays       {vis_dir}/")
    print(f"  BOP results              {results}")
    print(f"  AP table and chart       {results_dir}/scores_*")
    return 0


if __name__ == "__main__":
    sys.exit(main())
