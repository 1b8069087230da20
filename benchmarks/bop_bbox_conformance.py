"""bop_toolkit's own 2D detection figures on LM-O without masks: the golden values of
tests/runtime/test_lmo_bbox_conformance.py (golden/lmo_bbox.json).

Runs in bop_toolkit's Python (numpy, PIL and its requirements, the pycocotools fork), never in the project's:

    PY benchmarks/bop_bbox_conformance.py --bop-toolkit DIR [--lmo ../shared/data/real/lmo_dev]
        [--work /tmp/lmo_bbox] [--out tests/runtime/golden/lmo_bbox.json] [--commit SHA]

The LM-O test images of `--lmo` come without masks, and calc_gt_coco.py needs them. So a copy gets the masks
of tests/runtime/lmo_bbox_inputs.py (`mask/` the rectangle of `bbox_obj` inside the image, `mask_visib/`
`px_count_visib` of its pixels), from which calc_gt_coco derives what it would from BOP's own masks: the
box of the in-image silhouette and the visible area. Then bop_toolkit's scripts run unchanged
(benchmarks/bop_toolkit_side.py, its output in WORK/side.log): `calc_gt_coco.py --dataset lmo` on the BOP-19
targets and `eval_bop22_coco.py --ann_type bbox` on the crafted results. Written: the twelve figures and the
mean time of scores_bop22_coco_bbox.json, the count of annotations and of ignored ones, and a sha256 over the
sorted (im_id, category, bbox, area, ignore) of calc_gt_coco's annotations (the GT stays out of the repo).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "runtime"))
sys.path.insert(0, str(REPO / "benchmarks"))

from bop_toolkit_job import run_side  # noqa: E402
from lmo_bbox_inputs import SCENE, write_masks, write_results  # noqa: E402

STATS = ("AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large",
         "AR1", "AR10", "AR100", "AR_small", "AR_medium", "AR_large")
RESULTS = "crafted_lmo-test.json"


def gt_digest(annotations: list[dict]) -> str:
    """sha256 of the sorted (im_id, category, bbox, area, ignore) rows, as text."""
    rows = sorted((int(a["image_id"]), int(a["category_id"]), [int(v) for v in a["bbox"]], int(a["area"]),
                   int(bool(a["ignore"]))) for a in annotations)
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def prepare(lmo: Path, work: Path) -> Path:
    """WORK/datasets/lmo: lmo's JSON files, links to its images and models, and the crafted masks."""
    shutil.rmtree(work, ignore_errors=True)
    root = work / "datasets" / "lmo"
    scene = root / "test" / f"{SCENE:06d}"
    scene.mkdir(parents=True)
    for name in ("models", "models_eval"):
        (root / name).symlink_to((lmo / name).resolve())
    shutil.copy(lmo / "test_targets_bop19.json", root)
    source = lmo / "test" / f"{SCENE:06d}"
    for item in source.iterdir():
        (scene / item.name).symlink_to(item.resolve()) if item.is_dir() else shutil.copy(item, scene)
    count = write_masks(lmo, scene)
    print(f"{root}: {count} crafted mask pairs")
    return root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bop-toolkit", type=Path, required=True, help="a thodan/bop_toolkit checkout")
    parser.add_argument("--lmo", type=Path, default=REPO.parent / "shared" / "data" / "real" / "lmo_dev")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lmo_bbox"))
    parser.add_argument("--commit", default="(commit not given)", help="the checkout's commit, for the record")
    parser.add_argument("--out", type=Path, default=REPO / "tests" / "runtime" / "golden" / "lmo_bbox.json")
    args = parser.parse_args(argv)
    work = args.work.resolve()
    root = prepare(args.lmo, work)
    write_results(args.lmo, work / "results" / RESULTS)
    datasets = work / "datasets"
    run_side(sys.executable, args.bop_toolkit.resolve(), datasets, "lmo", [
        {"script": "calc_gt_coco", "argv": ["--dataset", "lmo", "--dataset_split", "test", "--datasets_path",
                                            str(datasets)]},
        {"script": "eval_bop22_coco", "argv": ["--result_filenames", RESULTS, "--results_path",
                                               str(work / "results"), "--eval_path", str(work / "eval"),
                                               "--ann_type", "bbox", "--targets_filename",
                                               "test_targets_bop19.json"]}], work / "side.log")
    scores = json.loads((work / "eval" / RESULTS[:-5] / "scores_bop22_coco_bbox.json").read_text())
    coco = json.loads((root / "test" / f"{SCENE:06d}" / "scene_gt_coco.json").read_text())
    golden = {"computed_by": f"benchmarks/bop_bbox_conformance.py with thodan/bop_toolkit {args.commit}",
              "stats": [scores[s] for s in STATS], "average_time_per_image": scores["average_time_per_image"],
              "annotations": len(coco["annotations"]),
              "ignored": sum(bool(a["ignore"]) for a in coco["annotations"]),
              "images": len(coco["images"]), "gt_digest": gt_digest(coco["annotations"])}
    args.out.write_text(json.dumps(golden, indent=1) + "\n")
    print(json.dumps(golden, indent=1))


if __name__ == "__main__":
    main()
