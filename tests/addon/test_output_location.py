"""cnos-onboard and cnos-render-scene check their --out location before any work: one line naming it."""

import subprocess
from pathlib import Path

import pytest
import trimesh

from blender_addon.cli import main as onboard_cli
from blender_addon.scenes.cli import main as scene_cli

SPEC = Path(__file__).resolve().parents[2] / "scenes" / "tabletop.toml"


@pytest.fixture
def model(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box((0.05, 0.03, 0.02)).export(path)
    return path


def run(command: str, model: Path, out: Path) -> int:
    if command == "cnos-onboard":
        return onboard_cli([str(model), "--out", str(out), "--views", "12", "--samples", "1", "--resolution", "32"])
    return scene_cli([str(SPEC), "--out", str(out), "--images", "1", "--samples", "1"])


def error_line(capsys) -> str:
    (line,) = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return line


@pytest.mark.parametrize("command", ["cnos-onboard", "cnos-render-scene"])
def test_an_out_under_a_file_is_refused_first(command, model, tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("a file")
    out = tmp_path / "notes.txt" / "pack"
    assert run(command, model, out) == 2
    assert error_line(capsys).endswith(f"{out}: cannot be written, {tmp_path / 'notes.txt'} is a file, not a folder")
    assert (tmp_path / "notes.txt").read_text() == "a file"


@pytest.fixture
def read_only(tmp_path):
    """A folder on a read-only bind mount: it refuses writes even to root, which os.access would not show."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    if subprocess.run(["mount", "--bind", "-o", "ro", str(folder), str(folder)], capture_output=True).returncode:
        pytest.skip("a read-only bind mount needs root with CAP_SYS_ADMIN")
    yield folder
    subprocess.run(["umount", str(folder)], check=True)


@pytest.mark.parametrize("command", ["cnos-onboard", "cnos-render-scene"])
def test_an_out_in_a_read_only_folder_is_refused_first(command, model, read_only, capsys):
    out = read_only / "new" / "pack"
    assert run(command, model, out) == 2
    assert error_line(capsys).endswith(f"{out}: cannot be written, {read_only} is not writable "
                                       "(Read-only file system)")


@pytest.mark.parametrize("command", ["cnos-onboard", "cnos-render-scene"])
def test_a_plain_file_as_out_is_refused_before_the_lock(command, model, tmp_path, capsys):
    out = tmp_path / "afile"
    out.write_text("a file")
    assert run(command, model, out) == 2
    assert error_line(capsys).endswith(f"{out}: exists and is not a folder")
    assert out.read_text() == "a file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "box.stl"]  # no .afile.lock


def test_an_out_inside_a_pack_is_refused_before_the_lock(model, tmp_path, capsys):
    pack = tmp_path / "pack"
    (pack / "templates").mkdir(parents=True)
    (pack / "pack.json").write_text('{"format": "cnos-template-pack", "version": 2, "objects": []}')
    assert run("cnos-onboard", model, pack / "templates") == 2
    assert error_line(capsys).endswith(f"{pack / 'templates'}: is inside the template pack {pack}; "
                                       "choose a folder outside it")
    assert sorted(p.relative_to(pack).as_posix() for p in pack.rglob("*")) == ["pack.json", "templates"]
