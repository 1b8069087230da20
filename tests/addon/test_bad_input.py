"""Bad input gets an InputError naming the file and the problem, and leaves nothing behind."""

import re
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh
from helpers.pack_checks import FLAT_PLY

from blender_addon.core.config import OnboardConfig
from blender_addon.core.errors import InputError
from blender_addon.core.onboard import onboard

TINY = OnboardConfig(views=12, samples=1, resolution=32)
REPO = Path(__file__).resolve().parents[2]
NONFINITE_PLY = b"""ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
end_header
0 0 0
0.1 0 0
nan 0.1 0
0 inf 0.1
3 0 1 2
3 0 1 3
"""


def binary_ply(vertices: np.ndarray, order: str) -> bytes:
    """A big- or little-endian PLY of a fan of triangles, with a colour property after x, y, z."""
    rows = np.zeros(len(vertices), [("x", order + "f4"), ("y", order + "f4"), ("z", order + "f4"), ("red", "u1")])
    rows["x"], rows["y"], rows["z"] = vertices.T
    faces = np.zeros(len(vertices) - 2, [("n", "u1"), ("v", order + "i4", 3)])
    faces["n"], faces["v"] = 3, [(0, i, i + 1) for i in range(1, len(vertices) - 1)]
    endian = "big" if order == ">" else "little"
    header = (f"ply\nformat binary_{endian}_endian 1.0\nelement vertex {len(rows)}\nproperty float x\n"
              f"property float y\nproperty float z\nproperty uchar red\nelement face {len(faces)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    return header.encode() + rows.tobytes() + faces.tobytes()


def _bad_models(folder, shared):
    truncated = folder / "truncated.ply"
    data = (shared / "lm_example" / "obj_000005.ply").read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    textured = folder / "hope_copy.ply"
    shutil.copy(shared / "cnos_demo" / "hope_000002.ply", textured)  # without its texture next to it
    (folder / "empty.ply").write_bytes(b"")
    (folder / "flat.ply").write_bytes(FLAT_PLY)
    (folder / "model.fbx").write_bytes(b"Kaydara FBX Binary")
    (folder / "noply.ply").write_bytes(b"solid nonsense\n")
    (folder / "nonfinite.ply").write_bytes(NONFINITE_PLY)
    fan = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, -np.inf], [0, 0.05, 0.1]])
    (folder / "nonfinite_binary.ply").write_bytes(binary_ply(fan, ">"))
    return {
        "empty.ply": "empty",
        "truncated.ply": "truncated or corrupt",
        "hope_copy.ply": "hope_000002.png is missing",
        "model.fbx": "unknown model extension",
        "flat.ply": "zero-size mesh",
        "noply.ply": "not a PLY file",
        "missing.ply": "not found",
        "nonfinite.ply": "2 of 4 vertices have NaN or infinite coordinates",
        "nonfinite_binary.ply": "1 of 5 vertices have NaN or infinite coordinates",
    }


@pytest.mark.parametrize("name", ["empty.ply", "truncated.ply", "hope_copy.ply", "model.fbx", "flat.ply",
                                  "noply.ply", "missing.ply", "nonfinite.ply", "nonfinite_binary.ply"])
def test_bad_model_is_named_and_nothing_is_written(name, tmp_path, shared_real):
    models = tmp_path / "models"
    models.mkdir()
    expected = _bad_models(models, shared_real)[name]
    out = tmp_path / "pack"
    with pytest.raises(InputError) as error:
        onboard([models / name], out, TINY)
    assert name in str(error.value) and expected in str(error.value)
    assert "\n" not in str(error.value)
    # no pack, no temporary folder (the lock file may stay, test_pack_lock.py)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != ".pack.lock") == ["models"]
    assert not [obj for obj in bpy.data.objects if obj.type == "MESH"]


def test_obj_whose_material_names_a_missing_texture(tmp_path):
    mesh = trimesh.creation.box((0.05, 0.05, 0.05))
    mesh.export(tmp_path / "box.obj")
    (tmp_path / "box.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin_diffuse.png\n")
    text = (tmp_path / "box.obj").read_text()
    (tmp_path / "box.obj").write_text("mtllib box.mtl\nusemtl skin\n" + text)
    with pytest.raises(InputError, match=r"box\.obj: texture file .*skin_diffuse\.png is missing"):
        onboard([tmp_path / "box.obj"], tmp_path / "pack", TINY)
    assert not (tmp_path / "pack").exists()


def test_a_bad_model_after_a_good_one_keeps_the_previous_pack(tmp_path, shared_real):
    good = tmp_path / "cube.stl"
    trimesh.creation.box((0.04, 0.04, 0.04)).export(good)
    pack = onboard([good], tmp_path / "pack", TINY)
    before = {p: p.read_bytes() for p in pack.rglob("*") if p.is_file()}
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes((shared_real / "lm_example" / "obj_000005.ply").read_bytes()[:5000])
    with pytest.raises(InputError, match="truncated"):
        onboard([good, truncated], pack, TINY, obj_ids=[1, 2])
    assert {p: p.read_bytes() for p in pack.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "cube.stl", "pack", "truncated.ply"]


@pytest.mark.parametrize("count, obj_ids, match", [(2, [1, 1], "distinct"), (1, [0], "distinct"),
                                                    (2, [1], "1 obj ids for 2 models")])
def test_bad_obj_ids(count, obj_ids, match, tmp_path):
    cubes = []
    for index in range(count):
        trimesh.creation.box((0.04, 0.04, 0.04)).export(tmp_path / f"cube{index}.stl")
        cubes.append(tmp_path / f"cube{index}.stl")
    with pytest.raises(InputError, match=match):
        onboard(cubes, tmp_path / "pack", TINY, obj_ids=obj_ids)
    assert not (tmp_path / "pack").exists()


def test_units_auto_warns_about_an_implausible_size_naming_the_file(tmp_path):
    tiny, huge, normal = tmp_path / "tiny.stl", tmp_path / "huge.stl", tmp_path / "normal.stl"
    trimesh.creation.box((0.0004, 0.0004, 0.0004)).export(tiny)  # auto -> m: 0.69 mm across
    trimesh.creation.box((20000, 20000, 20000)).export(huge)  # auto -> mm: 34.6 m across
    trimesh.creation.box((40, 40, 40)).export(normal)  # auto -> mm: 6.9 cm across
    messages = []
    onboard([tiny, huge, normal], tmp_path / "pack", TINY, progress=lambda step: messages.append(step.message))
    warnings = [message for message in messages if message.startswith("warning:")]
    assert len(warnings) == 2
    assert f"{tiny}: diameter 0.0006928 m after units auto -> m is implausible" in warnings[0]
    assert f"{huge}: diameter 34.64 m after units auto -> mm is implausible" in warnings[1]


def limited_file_size(limit: int):
    """preexec_fn: the child may write files of at most `limit` bytes, as on a full disk (`ulimit -f`)."""
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


@pytest.mark.parametrize("model,resolution,limit,names", [
    ("cube", 32, 32 * 1024, r"cnos_view_\w+\.exr: truncated or corrupt EXR \(32768 bytes: .*\); the file size "
                            r"limit \(ulimit -f\) of 32768 bytes is reached"),
    ("ball", 16, 256 * 1024, r"models/obj_000002\.ply: cannot be written \(File too large; the file size limit "
                             r"\(ulimit -f\)( of \d+ bytes)? is reached\)"),
])
def test_a_full_disk_during_onboarding_is_one_line_and_keeps_the_previous_pack(model, resolution, limit, names,
                                                                               tmp_path):
    """The per-view EXR that Cycles writes comes out truncated (Cycles reports no error), or a pack file fails
    with EFBIG: one line naming the file and the cause, exit 2, the previous pack untouched, nothing left."""
    mesh = trimesh.creation.box((0.05, 0.03, 0.02)) if model == "cube" else \
        trimesh.creation.icosphere(subdivisions=5, radius=0.03)  # a 1 MB model file
    mesh.export(tmp_path / f"{model}.stl")
    pack = onboard([tmp_path / f"{model}.stl"], tmp_path / "pack", OnboardConfig(views=12, samples=1,
                                                                             resolution=resolution))
    before = {p.relative_to(pack): p.read_bytes() for p in pack.rglob("*") if p.is_file()}
    command = [sys.executable, "-m", "blender_addon.cli", str(tmp_path / f"{model}.stl"), "--out", str(pack),
               "--obj-ids", "2", "--views", "12", "--samples", "1", "--resolution", str(resolution)]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300,
                          preexec_fn=limited_file_size(limit))
    assert done.returncode == 2, done.stderr
    line = done.stderr.replace("\r", "\n").strip().splitlines()[-1]
    assert "Traceback" not in done.stderr
    assert re.fullmatch(rf"cnos-onboard: error: \S*{names}", line), line
    assert {p.relative_to(pack): p.read_bytes() for p in pack.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", f"{model}.stl", "pack"]


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs: room for one small object's templates, not two."""
    folder = tmp_path / "disk"
    folder.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)],
                      capture_output=True).returncode:
        pytest.skip("mounting a tmpfs needs root with CAP_SYS_ADMIN")
    yield folder
    subprocess.run(["umount", str(folder)], check=True)


def test_a_full_device_during_onboarding_is_one_line_and_keeps_the_previous_pack(small_disk, tmp_path):
    trimesh.creation.box((0.05, 0.03, 0.02)).export(tmp_path / "cube.stl")
    command = [sys.executable, "-m", "blender_addon.cli", str(tmp_path / "cube.stl"), "--out",
               str(small_disk / "pack"), "--views", "12", "--samples", "1", "--resolution", "32", "--no-depth"]
    assert subprocess.run(command + ["--obj-ids", "1"], cwd=REPO, capture_output=True, timeout=300).returncode == 0
    before = {p.relative_to(small_disk): p.read_bytes() for p in small_disk.rglob("*") if p.is_file()}
    done = subprocess.run(command + ["--obj-ids", "2"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    line = done.stderr.replace("\r", "\n").strip().splitlines()[-1]
    assert "Traceback" not in done.stderr
    assert re.fullmatch(rf"cnos-onboard: error: {small_disk}/\.pack\.partial-\S+/templates/000002/\S+\.png: "
                        r"cannot be written \(No space left on device\)", line), line
    assert {p.relative_to(small_disk): p.read_bytes() for p in small_disk.rglob("*") if p.is_file()} == before
