"""`cnos infer-bop` then `cnos eval` on a synthetic BOP dataset whose templates come from its train_pbr split.

Chain: numpy-made train_pbr + test splits -> pbr-templates pack -> efficientnet_lite0 bank -> infer-bop -> eval.
"""

import argparse
import json

import numpy as np
import pytest
from helpers.synthetic_bop import write_test_split, write_train_pbr

from cnos_runtime import bop_io
from cnos_runtime.bank import build_bank, save_bank
from cnos_runtime.commands import infer_bop as infer_command
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.evaluation import EvaluationConfig, evaluate
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack


@pytest.fixture(scope="module")
def dataset_and_bank(tmp_path_factory):
    work = tmp_path_factory.mktemp("infer")
    root = work / "synth"
    rng = np.random.default_rng(3)
    write_train_pbr(root, rng, colour_by_image=False)
    targets = write_test_split(root, rng, images=4)
    # Image 3 is left out of the targets: infer-bop must not process it.
    bop_io.save_json_atomic(root / bop_io.TARGETS_FILE, [t for t in targets if t["im_id"] != 3])
    bop_io.save_json_atomic(root / "one_image_targets.json", [t for t in targets if t["im_id"] == 1])
    pack = write_pbr_pack(root, work / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    bank_path = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                          work / "bank.safetensors")
    return root, bank_path


def infer(*argv):
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    return infer_command.run(parser.parse_args([str(a) for a in argv]))


def test_gt_proposals_run_only_the_targets_and_evaluate(dataset_and_bank, tmp_path, capsys):
    root, bank = dataset_and_bank
    assert infer(root, "--bank", bank, "--proposals", "gt", "--method", "cnosgt", "--out", tmp_path / "res",
                 "--vis", tmp_path / "vis") == 0
    results_path = tmp_path / "res" / "cnosgt_synth-test.json"
    results = json.loads(results_path.read_text())
    assert {r["image_id"] for r in results} == {0, 1, 2}  # image 3 is not a target
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == [f"000000_00000{i}.png" for i in range(3)]
    timings = json.loads(results_path.with_suffix(".timings.json").read_text())
    assert [t["image_id"] for t in timings] == [0, 1, 2]
    assert "3 target images" in capsys.readouterr().out

    # The proposals are the GT visible masks themselves, so every detection has IoU 1 with its instance; the
    # two objects differ in colour (red box, blue tall box), which any ImageNet descriptor tells apart.
    # So each GT is found once with the right label: AP 1 exactly, unless a label is wrong.
    report = evaluate(results_path, root, "test", EvaluationConfig())
    assert report.stats["AP"] == pytest.approx(1.0)
    assert report.per_object_ap == {1: pytest.approx(1.0), 2: pytest.approx(1.0)}
    assert report.counts["results_evaluated"] == report.counts["gt"] == 6


@pytest.mark.slow
def test_classical_proposals_find_something(dataset_and_bank, tmp_path):
    root, bank = dataset_and_bank
    # One image: the classical proposer works at width 640 and describes up to 200 regions (~20 s on CPU).
    assert infer(root, "--bank", bank, "--proposals", "classical", "--method", "cnos", "--out", tmp_path,
                 "--targets", "one_image_targets.json") == 0
    config = EvaluationConfig(targets_filename="one_image_targets.json")
    report = evaluate(tmp_path / "cnos_synth-test.json", root, "test", config)
    # Uniform boxes on a uniform grey background are easy segments: at least one object is found at IoU 0.5
    # with the top score (AP50 of that object 1, of the other >= 0 -> mean >= 0.5).
    assert report.stats["AP50"] >= 0.5


def test_bad_method_name_and_missing_targets(dataset_and_bank, tmp_path):
    from cnos_runtime.errors import CnosError

    root, bank = dataset_and_bank
    with pytest.raises(CnosError, match="without '_'"):
        infer(root, "--bank", bank, "--proposals", "gt", "--method", "my_method", "--out", tmp_path)
    with pytest.raises(CnosError, match="nope.json: file not found"):
        infer(root, "--bank", bank, "--proposals", "gt", "--method", "m", "--out", tmp_path, "--targets", "nope.json")


def resume_settings(root, bank, out, *extra) -> dict:
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    args = parser.parse_args([str(a) for a in (root, "--bank", bank, "--method", "cnos", "--out", out, *extra)])
    return infer_command.checkpoint_settings(args)


@pytest.mark.parametrize("first, second, changed", [
    (["--proposals", "sam2", "--sam2-model", "hiera_t"], ["--proposals", "sam2", "--sam2-model", "hiera_l"],
     "proposer_config"),
    (["--proposals", "sam2"], ["--proposals", "sam2", "--half"], "half"),
    (["--proposals", "sam", "--sam-model", "vit_b"], ["--proposals", "sam"], "proposer_config"),
    (["--proposals", "classical"], ["--proposals", "classical", "--scoring", "sam6d"], "config"),
    (["--proposals", "classical"], ["--proposals", "classical", "--classical-width", "320"], "proposer_config"),
    (["--proposals", "classical"], ["--proposals", "classical", "--pose"], "pose"),
    (["--proposals", "classical", "--pose"], ["--proposals", "classical", "--pose", "--pose-objects", "1"],
     "pose.objects"),
])
def test_resume_refuses_checkpoints_made_with_another_model_or_precision(dataset_and_bank, tmp_path, first, second,
                                                                         changed):
    from cnos_runtime.checkpoints import Checkpoints
    from cnos_runtime.errors import CnosError

    root, bank = dataset_and_bank
    out = tmp_path / "cnos_synth-test.json"
    Checkpoints(out, resume_settings(root, bank, tmp_path, *first))  # a stopped run's settings.json
    Checkpoints(out, resume_settings(root, bank, tmp_path, *first), resume=True)  # the same run resumes
    with pytest.raises(CnosError, match=rf"checkpoints were made with other settings \(.*\b{changed}\b"):
        Checkpoints(out, resume_settings(root, bank, tmp_path, *second), resume=True)
