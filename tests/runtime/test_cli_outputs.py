"""Outputs of the `cnos` commands: checked before any work, and all-or-nothing with the overlays."""

import subprocess

import pytest
from helpers.synthetic_scene import NATIVE_CLASSICAL, NATIVE_CLASSICAL_ARGS, scene
from PIL import Image

from cnos_runtime import batch
from cnos_runtime.bank import load_bank
from cnos_runtime.cli import main
from cnos_runtime.commands import infer_bop, segment
from cnos_runtime.commands.segment import image_jobs
from cnos_runtime.config import OverlayConfig
from cnos_runtime.segmenter import build_segmenter


@pytest.fixture
def images(tmp_path):
    good = tmp_path / "a.png"
    Image.fromarray(scene()[0]).save(good)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    return good, bad


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a command builds its Segmenter (loads models) before its checks."""
    def refuse(*args, **kwargs):
        raise AssertionError("the segmenter was built before the checks")

    monkeypatch.setattr(segment, "segmenter_from_args", refuse)
    monkeypatch.setattr(infer_bop, "dataset_segmenter", refuse)


def one_error_line(capsys) -> str:
    (line,) = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return line


def test_a_bad_second_image_is_found_before_any_work_and_leaves_no_overlay(bank_file, images, tmp_path, capsys,
                                                                           no_work):
    out, vis = tmp_path / "results.json", tmp_path / "vis"
    assert main(["segment", *map(str, images), "--bank", str(bank_file), "--proposals", "classical",
                 *NATIVE_CLASSICAL_ARGS, "--out", str(out), "--vis", str(vis)]) == 1
    assert one_error_line(capsys) == f"cnos segment: error: {images[1]}: not a readable image (corrupt or " \
                                     "unsupported format)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "bad.png"]


@pytest.mark.slow  # five real segmentations (about 4 CPU-s each)
def test_overlays_are_written_only_when_every_image_succeeds(bank_file, images, tmp_path):
    segmenter = build_segmenter(load_bank(bank_file), "classical", NATIVE_CLASSICAL)
    real_segment, calls = segmenter.segment, []

    def fail_on_second(image, **context):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("a failure on the second image")
        return real_segment(image, **context)

    segmenter.segment = fail_on_second
    jobs = image_jobs([images[0], images[0]])
    with pytest.raises(RuntimeError, match="second image"), batch.staged_overlays(tmp_path / "vis") as stage:
        batch.segment_images(segmenter, jobs, overlay=OverlayConfig(), on_result=stage.add, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "bad.png"]  # no overlay, no staging folder
    segmenter.segment = real_segment
    with batch.staged_overlays(tmp_path / "vis") as stage:
        batch.segment_images(segmenter, jobs, overlay=OverlayConfig(), on_result=stage.add, progress=False)
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == ["a.png", "a_1.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "bad.png", "vis"]
    first = (tmp_path / "vis" / "a.png").read_bytes()
    (tmp_path / "vis" / "a.png").write_bytes(b"stale")
    (tmp_path / "vis" / "other.png").write_bytes(b"kept")
    with batch.staged_overlays(tmp_path / "vis") as stage:  # into an existing folder: file by file
        batch.segment_images(segmenter, jobs, overlay=OverlayConfig(), on_result=stage.add, progress=False)
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == ["a.png", "a_1.png", "other.png"]
    assert (tmp_path / "vis" / "a.png").read_bytes() == first
    assert (tmp_path / "vis" / "other.png").read_bytes() == b"kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "bad.png", "vis"]


def commands(tmp_path, bank_file, image, out):
    """Each command with an output `out` it cannot write; their other inputs are valid or never reached."""
    return {
        "segment": ["segment", str(image), "--bank", str(bank_file), "--proposals", "classical",
                    *NATIVE_CLASSICAL_ARGS, "--out", str(out)],
        "segment --vis": ["segment", str(image), "--bank", str(bank_file), "--proposals", "classical",
                          *NATIVE_CLASSICAL_ARGS, "--out", str(tmp_path / "ok.json"), "--vis", str(out)],
        "infer-bop": ["infer-bop", str(tmp_path / "dataset"), "--proposals", "classical", *NATIVE_CLASSICAL_ARGS,
                      "--method", "cnos", "--bank", str(bank_file), "--out", str(out)],
        "bank": ["bank", str(tmp_path / "pack"), "--out", str(out)],
        "eval": ["eval", str(tmp_path / "results.json"), "--dataset", str(tmp_path / "dataset"), "--out", str(out)],
        "pbr-templates": ["pbr-templates", str(tmp_path / "dataset"), "--out", str(out)],
    }


@pytest.mark.parametrize("command", ["segment", "segment --vis", "infer-bop", "bank", "eval", "pbr-templates"])
def test_an_output_under_a_file_is_refused_first(command, bank_file, images, tmp_path, capsys, no_work):
    (tmp_path / "notes.txt").write_text("a file")
    argv = commands(tmp_path, bank_file, images[0], tmp_path / "notes.txt" / "sub" / "out")[command]
    assert main(argv) == 1
    line = one_error_line(capsys)
    assert f"{tmp_path / 'notes.txt'}/sub/out" in line and f"{tmp_path / 'notes.txt'} is a file" in line, line


@pytest.fixture
def read_only(tmp_path):
    """A folder on a read-only bind mount: it refuses writes even to root, which os.access would not show."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    if subprocess.run(["mount", "--bind", "-o", "ro", str(folder), str(folder)], capture_output=True).returncode:
        pytest.skip("a read-only bind mount needs root with CAP_SYS_ADMIN")
    yield folder
    subprocess.run(["umount", str(folder)], check=True)


@pytest.mark.parametrize("command", ["segment", "segment --vis", "bank", "eval"])
def test_an_output_in_a_read_only_folder_is_refused_first(command, read_only, bank_file, images, tmp_path, capsys,
                                                          no_work):
    argv = commands(tmp_path, bank_file, images[0], read_only / "out")[command]
    assert main(argv) == 1
    line = one_error_line(capsys)
    assert f"{read_only / 'out'}: cannot be written, {read_only} is not writable (Read-only file system)" in line
