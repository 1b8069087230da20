"""`cnos pbr-templates` on a tiny synthetic train_pbr split made with numpy (box models, projected masks)."""

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.synthetic_bop import DEPTH_SCALE, K, box_corners, colour_of_image, project_hull, write_train_pbr

from cnos_runtime import bop_io
from cnos_runtime.atomic import default_mode
from cnos_runtime.cli import main
from cnos_runtime.commands import pbr_templates as command
from cnos_runtime.errors import CnosError
from cnos_runtime.icosphere import icosphere_directions
from cnos_runtime.pack import load_pack
from cnos_runtime.pack_commit import PackLock
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pbr") / "synth"
    return root, write_train_pbr(root, np.random.default_rng(0))


CONFIG = PbrTemplateConfig(views=12, resolution=64)
REPO = Path(__file__).resolve().parents[2]


def test_pack_is_valid_and_picks_the_nearest_fully_visible_instance(dataset, tmp_path):
    root, expected = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False)
    pack = load_pack(out)
    manifest = json.loads((out / "pack.json").read_text())
    assert manifest["viewpoints"] == {"source": "train_pbr", "subdivisions": 1, "count": 12,
                                      "dataset": "synth", "split": "train_pbr"}
    assert pack.obj_ids == [1, 2] and all(len(obj.views) == 12 for obj in pack.objects)
    for obj in pack.objects:
        sources = bop_io.load_json(out / "templates" / f"{obj.obj_id:06d}" / "view_sources.json")
        for view_id in range(12):
            im_id, angle = expected[obj.obj_id, view_id]  # not the decoy seen from exactly that direction
            assert sources[str(view_id)]["im_id"] == im_id
            assert sources[str(view_id)]["angle_to_viewpoint_deg"] == pytest.approx(angle, abs=1e-6)
            view = obj.views[view_id]
            rgb, mask = view.rgb(), view.mask()
            assert (rgb[~mask] == 0).all()  # black outside the visible mask (the source background is grey)
            # Away from the edge (where upscaling blends in the grey background) it is the instance's colour.
            inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            assert inner.sum() > 100
            assert np.abs(rgb[inner].astype(int) - colour_of_image(im_id)).max() <= 2
        assert (out / "models" / f"obj_{obj.obj_id:06d}.ply").is_file()


def test_pose_and_cropped_K_project_the_model_onto_the_template_mask(dataset, tmp_path):
    root, _ = dataset
    pack = load_pack(write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False))
    for obj in pack.objects:
        for view in obj.views:
            projected = project_hull(box_corners(obj.obj_id), view.cam_R_m2c, view.cam_t_m2c, view.K, (64, 64))
            mask = view.mask()
            iou = (projected & mask).sum() / (projected | mask).sum()
            # The source mask is rasterised at about 25 px and then upscaled 2.3x: its edge pixels move by up
            # to one source pixel, about 2 px of the template's 40-px-wide object.
            assert iou > 0.85, (obj.obj_id, view.view_id, iou)
            # A wrong principal point would shift the whole mask: the centroids agree to within one source
            # pixel (template pixels divided by the crop's scale factor).
            scale = view.K[0, 0] / K[0, 0]
            shift = np.argwhere(projected).mean(0) - np.argwhere(mask).mean(0)
            assert np.abs(shift).max() / scale < 1.0, (obj.obj_id, view.view_id, shift, scale)


def test_depth_is_cropped_in_mm(dataset, tmp_path):
    import OpenEXR

    root, _ = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False)
    pack = load_pack(out)
    view = pack.object(1).views[3]
    with OpenEXR.File(str(out / "templates" / "000001" / "depth" / "000003.exr")) as exr:
        depth = exr.channels()["Z"].pixels
    mask = view.mask()
    expected_mm = np.floor(view.cam_t_m2c[2] / DEPTH_SCALE) * DEPTH_SCALE  # the 16-bit PNG truncates
    assert (depth[~mask] == 0).all()
    # Nearest-neighbour resampling of the source depth (0 off the object) can miss at the mask's edge.
    inside = depth[mask]
    assert np.allclose(inside[inside > 0], expected_mm, atol=1e-3) and (inside > 0).mean() > 0.9


def test_rewrite_replaces_the_pack_atomically_and_errors_leave_it(dataset, tmp_path):
    root, _ = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, obj_ids=[1], progress=False)
    write_pbr_pack(root, out, config=CONFIG, obj_ids=[2], progress=False)
    assert load_pack(out).obj_ids == [2]
    assert out.stat().st_mode & 0o777 == default_mode(directory=True)  # not mkdtemp's private 0700
    with pytest.raises(CnosError, match=r"object 1 has no instance with visib_fract >= 1.01"):
        write_pbr_pack(root, out, config=PbrTemplateConfig(views=12, min_visib_fract=1.01), progress=False)
    with pytest.raises(CnosError, match="--views must be one of"):
        write_pbr_pack(root, out, config=PbrTemplateConfig(views=40), progress=False)
    # A failure half-way (a chosen image is unreadable) leaves the previous pack and no temporary folder.
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "train_pbr" / "000000" / "rgb" / "000030.png").write_bytes(b"")
    with pytest.raises(CnosError, match="000030.png"):
        write_pbr_pack(broken, out, config=CONFIG, progress=False)
    assert load_pack(out).obj_ids == [2]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "broken", "pack"]


def test_a_second_run_arriving_between_the_renames_of_the_first_waits(dataset, tmp_path, monkeypatch):
    """Two writes into one pack, the second starting while the first has moved the old pack aside: the
    second waits for the first's lock, both succeed, the later one's pack stays and nothing is left over
    (without the lock the first failed with Errno 39 and left a copy of the old pack behind)."""
    root, _ = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, obj_ids=[1], progress=False)
    second, errors, waiting = [], [], threading.Event()

    def run_second():
        try:
            write_pbr_pack(root, out, config=CONFIG, obj_ids=[2], progress=False)
        except BaseException as error:  # reported by the assertion below
            errors.append(error)

    real_rename, real_replace, real_acquire = os.rename, os.replace, PackLock.acquire

    def acquire(lock, wait=True):
        if wait and threading.current_thread() is not threading.main_thread():
            waiting.set()  # the second run found the lock held and waits for it
        return real_acquire(lock, wait)

    def between_renames(rename):
        def moved(source, target):
            rename(source, target)
            if Path(source) == out and not second:  # the old pack is aside, the new one not yet in place
                second.append(threading.Thread(target=run_second))
                second[0].start()
                waiting.wait(timeout=10)  # without the lock the second run goes on here, into the first's renames
                second[0].join(timeout=0.2)
        return moved

    monkeypatch.setattr(PackLock, "acquire", acquire)
    monkeypatch.setattr(os, "rename", between_renames(real_rename))
    monkeypatch.setattr(os, "replace", between_renames(real_replace))
    write_pbr_pack(root, out, config=CONFIG, obj_ids=[1, 2], progress=False)
    assert waiting.is_set() and second[0].is_alive()  # still waiting for the first run's lock
    second[0].join(timeout=60)
    assert errors == []
    assert load_pack(out).obj_ids == [2]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "pack"]


def test_runs_wait_for_the_packs_lock(dataset, tmp_path):
    """Two `cnos pbr-templates` into one pack while another run holds its lock: both say that they wait,
    write nothing meanwhile, and both finish once it is released."""
    root, _ = dataset
    out = tmp_path / "pack"
    command = [sys.executable, "-m", "cnos_runtime.cli", "pbr-templates", str(root), "--out", str(out),
               "--views", "12", "--resolution", "32"]
    logs = [tmp_path / f"run{obj_id}.err" for obj_id in (1, 2)]
    with PackLock(out):
        runs = [subprocess.Popen(command + ["--objects", str(obj_id)], cwd=REPO, stdout=subprocess.DEVNULL,
                                 stderr=log.open("w")) for obj_id, log in zip((1, 2), logs, strict=True)]
        deadline = time.time() + 120
        while time.time() < deadline and not all("waiting for another run" in log.read_text() for log in logs):
            assert all(run.poll() is None for run in runs), [log.read_text() for log in logs]
            time.sleep(0.1)
        assert all(f"waiting for another run writing {out} to finish" in log.read_text() for log in logs)
        time.sleep(0.3)
        assert all(run.poll() is None for run in runs) and not out.exists()
        assert list(tmp_path.glob(".pack.partial-*")) == []
    assert [run.wait(timeout=120) for run in runs] == [0, 0], [log.read_text() for log in logs]
    assert load_pack(out).obj_ids in ([1], [2])
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".err") == [".pack.lock", "pack"]


def test_command_line(dataset, tmp_path, capsys):
    root, _ = dataset
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args([str(root), "--out", str(tmp_path / "p"), "--views", "12", "--resolution", "32",
                              "--objects", "2"])
    assert command.run(args) == 0
    assert load_pack(tmp_path / "p").object(2).load_masks().shape == (12, 32, 32)
    assert "template pack:" in capsys.readouterr().out


# The 12 base vertices of Blender's icosphere, from icovert[] in Blender's bmo_primitive.cc (radius 200).
BLENDER_ICOVERT = np.array([
    [0.0, 0.0, -200.0], [144.72, -105.144, -89.443], [-55.277, -170.128, -89.443], [-178.885, 0.0, -89.443],
    [-55.277, 170.128, -89.443], [144.72, 105.144, -89.443], [55.277, -170.128, 89.443],
    [-144.72, -105.144, 89.443], [-144.72, 105.144, 89.443], [55.277, 170.128, 89.443],
    [178.885, 0.0, 89.443], [0.0, 0.0, 200.0]]) / 200.0


def nearest_distances(a, b):
    return np.linalg.norm(a[:, None] - b[None], axis=-1).min(axis=1)


def test_icosphere_matches_blenders_vertex_table_and_counts():
    directions = icosphere_directions(1)
    assert nearest_distances(directions, BLENDER_ICOVERT).max() < 1e-4
    assert nearest_distances(BLENDER_ICOVERT, directions).max() < 1e-4
    for subdivisions, count in ((1, 12), (2, 42), (3, 162), (4, 642)):
        points = icosphere_directions(subdivisions)
        assert points.shape == (count, 3)
        assert np.allclose(np.linalg.norm(points, axis=1), 1.0)


@pytest.mark.blender
@pytest.mark.parametrize("subdivisions", [1, 2, 3, 4])
def test_icosphere_equals_bpy_primitive_ico_sphere_add(subdivisions):
    pytest.importorskip("bpy")
    from blender_addon.core.viewpoints import icosphere_viewpoints

    blender = icosphere_viewpoints(subdivisions)
    ours = icosphere_directions(subdivisions)
    assert blender.shape == ours.shape
    # Blender stores float32 vertices: agreement to 1e-5, far below the 0.1+ spacing of even 642 vertices.
    assert nearest_distances(ours, blender).max() < 1e-4 and nearest_distances(blender, ours).max() < 1e-4


def test_an_out_inside_a_pack_a_file_or_another_folder_is_refused_before_the_lock(dataset, tmp_path, capsys):
    root, _ = dataset
    pack = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, obj_ids=[1], progress=False)
    (tmp_path / "afile").write_text("a file")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "holiday.jpg").write_bytes(b"jpeg")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    refusals = {pack / "templates": f"{pack / 'templates'}: is inside the template pack {pack}",
                tmp_path / "afile": f"{tmp_path / 'afile'}: cannot be written, it exists and is not a folder",
                tmp_path / "photos": f"{tmp_path / 'photos'}: exists, is not empty and is not a template pack"}
    for out, message in refusals.items():
        assert main(["pbr-templates", str(root), "--out", str(out), "--views", "12", "--resolution", "32"]) == 1
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith(f"cnos pbr-templates: error: {message}"), line
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # no lock files either
    assert load_pack(pack).obj_ids == [1]
