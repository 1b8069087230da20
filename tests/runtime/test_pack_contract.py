"""The add-on and the runtime agree on the pack layout, the version rule and the pack-commit protocol
(docs/template-pack.md), without bpy.

The add-on's names live in blender_addon/core/pack_layout.py (plain Python that imports nothing, loaded from
its file), its boxes in core/bop_format.py and its commit protocol in core/swap.py: plain Python as well
(numpy, filelock), imported without bpy.
"""

import ast
import importlib.util
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from blender_addon.core import bop_format, swap
from cnos_runtime import pack, pack_commit

REPO = Path(__file__).resolve().parents[2]
CORE = REPO / "blender_addon" / "core"


def load_addon_module(name: str):
    spec = importlib.util.spec_from_file_location(f"addon_{name}", CORE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def layout():
    return load_addon_module("pack_layout")


def test_addon_layout_module_imports_nothing():
    tree = ast.parse((CORE / "pack_layout.py").read_text())
    assert not [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]


def test_addon_pack_writer_takes_its_names_from_the_layout_module():
    """core/pack.py defines none of the layout names itself, so pack_layout.py is what the add-on writes."""
    tree = ast.parse((CORE / "pack.py").read_text())
    names = {"FORMAT", "VERSION", "MANIFEST", "object_folder", "model_file", "texture_file", "version_supported",
             "view_file", "mask_file", "RGB_DIR", "MASK_DIR", "MASK_VISIB_DIR", "DEPTH_DIR"}
    defined = {target.id for node in tree.body if isinstance(node, ast.Assign) for target in ast.walk(node)
               if isinstance(target, ast.Name) and isinstance(target.ctx, ast.Store)}
    defined |= {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert not defined & names
    imported = {alias.name for node in tree.body if isinstance(node, ast.ImportFrom) and node.module == "pack_layout"
                for alias in node.names}
    assert imported == names


def test_format_manifest_and_written_version_agree(layout):
    assert (layout.FORMAT, layout.MANIFEST, layout.VERSION) == (pack.PACK_FORMAT, pack.MANIFEST_NAME,
                                                               pack.PACK_VERSION)
    assert layout.MODEL_TO_SOURCE == pack.MODEL_TO_SOURCE


@pytest.mark.parametrize("obj_id", [1, 7, 42, 999999])
def test_object_and_model_paths_agree(layout, obj_id):
    assert layout.object_folder(obj_id) == pack.object_folder(obj_id)
    assert layout.model_file(obj_id) == pack.model_file(obj_id)
    assert layout.texture_file(obj_id) == pack.texture_file(obj_id)


@pytest.mark.parametrize("view_id", [0, 5, 641])
def test_view_and_mask_files_agree(layout, view_id):
    dirs = ("RGB_DIR", "MASK_DIR", "MASK_VISIB_DIR", "DEPTH_DIR")
    assert [getattr(layout, name) for name in dirs] == [getattr(pack, name) for name in dirs]
    for kind in (pack.RGB_DIR, pack.DEPTH_DIR):
        assert layout.view_file(kind, view_id) == pack.view_file(kind, view_id)
        assert layout.view_file(kind, view_id, ".exr") == pack.view_file(kind, view_id, ".exr")
    for kind in (pack.MASK_DIR, pack.MASK_VISIB_DIR):
        assert layout.mask_file(kind, view_id) == pack.mask_file(kind, view_id)
    # What the runtime reads from a pack it writes is what the add-on writes: BOP's instance-mask name.
    assert pack.template_mask_file(pack.PACK_VERSION, view_id) == layout.mask_file(layout.MASK_VISIB_DIR, view_id)


VERSIONS = [1, "1", "1.0", "1.3", "1.10.2", 2, "2", "2.0", 0, "0.9", 1.0, True, None, "", "1.", ".1", "1.x",
            "one", " 1", "١", [1], {"major": 1}]


def test_version_rule_agrees(layout):
    addon = [layout.version_supported(version) for version in VERSIONS]
    runtime = [pack.major_version(version) == pack.major_version(pack.PACK_VERSION) for version in VERSIONS]
    assert addon == runtime
    # The rule itself (docs/template-pack.md): writers write major version 2 (an integer, or a "2" / "2.MINOR"
    # string) and extend only such packs; the runtime also reads the older major version 1.
    assert [version for version, ok in zip(VERSIONS, runtime, strict=True) if ok] == [2, "2", "2.0"]
    read = [version for version in VERSIONS if pack.major_version(version) in pack.READ_VERSIONS]
    assert read == [1, "1", "1.0", "1.3", "1.10.2", 2, "2", "2.0"]


@pytest.mark.parametrize("mask", [np.zeros((4, 5), bool), np.eye(4, 6, 1, dtype=bool)])
def test_boxes_agree(mask):
    assert bop_format.mask_bbox(mask) == pack.mask_box(mask)


def test_empty_box_is_bop_toolkits():
    assert pack.mask_box(np.zeros((3, 3), bool)) == pack.EMPTY_BOX == [-1, -1, -1, -1]


def test_boxes_follow_calc_2d_bbox():
    # bop_toolkit's misc.calc_2d_bbox: width = x_max - x_min, so a one-pixel mask has width 0.
    assert pack.mask_box(np.eye(4, 6, 1, dtype=bool)) == [1, 0, 3, 3]
    one = np.zeros((3, 3), bool)
    one[1, 2] = True
    assert pack.mask_box(one) == [2, 1, 0, 0]


# The pack-commit protocol (docs/template-pack.md, "Writing"): the add-on's core/swap.py and the runtime's
# pack_commit.py are two implementations; both take the same lock, write the same journal and recover each
# other's interrupted commits.

def sides():
    return {"addon": (swap, swap.OutputLock), "runtime": (pack_commit, pack_commit.PackLock)}


def test_both_sides_name_the_lock_and_journal_alike(tmp_path):
    (addon, _), (runtime, _) = sides().values()
    out = tmp_path / "pack"
    assert addon.lock_path(out) == runtime.lock_path(out) == tmp_path / ".pack.lock"
    assert addon.journal_path(out) == runtime.journal_path(out) == tmp_path / ".pack.journal"


@pytest.mark.parametrize("holder", ["addon", "runtime"])
def test_each_sides_lock_excludes_the_other(tmp_path, holder):
    locks = {side: lock for side, (_, lock) in sides().items()}
    other = locks["runtime" if holder == "addon" else "addon"](tmp_path / "pack")
    with locks[holder](tmp_path / "pack"):
        assert not other.acquire(wait=False)
    assert other.acquire(wait=False)
    other.release()


CRASHING_COMMIT = """
import os, shutil, sys
from pathlib import Path

side, out, point = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
if side == "addon":
    from blender_addon.core import swap as protocol
    lock = protocol.OutputLock(out)
else:
    from cnos_runtime import pack_commit as protocol
    lock = protocol.PackLock(out)
calls = {"rename": 0}
real_rename, real_replace, real_rmtree, real_unlink = os.rename, os.replace, shutil.rmtree, Path.unlink


def rename(source, target):
    calls["rename"] += 1
    if point == f"rename-{calls['rename']}":
        os._exit(9)
    real_rename(source, target)


def replace(source, target):
    if point == "journal" and str(target).endswith(".journal"):
        os._exit(9)
    real_replace(source, target)


def rmtree(path, *args, **kwargs):
    if point == "removal":  # half of the old copy is gone when the process dies
        os.unlink(next(p for p in Path(path).rglob("*") if p.is_file()))
        os._exit(9)
    real_rmtree(path, *args, **kwargs)


def unlink(path, *args, **kwargs):
    if point == "journal-removal" and path.name.endswith(".journal"):
        os._exit(9)
    real_unlink(path, *args, **kwargs)


os.rename, os.replace, shutil.rmtree, Path.unlink = rename, replace, rmtree, unlink
lock.acquire()
tmp = protocol.start_empty(out)
(tmp / "version.txt").write_text("new")
(tmp / "templates").mkdir()
(tmp / "templates" / "view.png").write_text("new view")
if point == "writing":  # killed before the commit starts
    os._exit(9)
protocol.commit(tmp, out)
"""

# crash point -> what the folder holds afterwards: the commit is decided once its journal is written
CRASH_POINTS = {"writing": "old", "journal": "old", "rename-1": "new", "rename-2": "new", "removal": "new",
                "journal-removal": "new", "none": "new"}


def folder_state(folder: Path) -> dict[str, str]:
    """Every entry of folder but the lock file: folders -> the content of their version.txt."""
    return {p.name: (p / "version.txt").read_text() if (p / "version.txt").is_file() else "?"
            for p in folder.iterdir() if p.name != ".pack.lock"}


def crash_commit(side: str, pack_dir: Path, point: str) -> None:
    """Run CRASHING_COMMIT in a forked child process (this one's modules already imported), which dies at
    `point` with exit status 9 as a killed writer would, or commits and exits 0."""
    child = os.fork()
    if child == 0:  # the child: never returns into pytest
        status = 1
        try:
            sys.argv = ["-c", side, str(pack_dir), point]
            exec(CRASHING_COMMIT, {"__name__": "__main__"})
            status = 0
        finally:
            os._exit(status)
    _, wait_status = os.waitpid(child, 0)
    assert os.waitstatus_to_exitcode(wait_status) == (0 if point == "none" else 9)


@pytest.mark.parametrize("point", CRASH_POINTS)
@pytest.mark.parametrize("writer,recoverer", [("addon", "addon"), ("runtime", "runtime"), ("addon", "runtime"),
                                              ("runtime", "addon")])
def test_a_crash_at_any_commit_step_is_recovered_by_either_side(tmp_path, writer, recoverer, point):
    pack_dir = tmp_path / "pack"
    (pack_dir / "templates").mkdir(parents=True)
    (pack_dir / "version.txt").write_text("old")
    (pack_dir / "templates" / "view.png").write_text("old view")
    crash_commit(writer, pack_dir, point)
    _, lock = sides()[recoverer]
    with lock(pack_dir):  # the next run's recovery
        pass
    assert folder_state(tmp_path) == {"pack": CRASH_POINTS[point]}
    assert (pack_dir / "templates" / "view.png").read_text() == f"{CRASH_POINTS[point]} view"


@pytest.mark.parametrize("side", ["addon", "runtime"])
def test_the_journal_format_is_one(tmp_path, side):
    """Killed between the journal and the first rename: the journal names the new and the old sibling only."""
    pack_dir = tmp_path / "pack"
    pack_dir.mkdir()
    crash_commit(side, pack_dir, "rename-1")
    state = json.loads((tmp_path / ".pack.journal").read_text())
    assert sorted(state) == ["new", "old"]
    assert re.fullmatch(r"\.pack\.partial-\d+-[0-9a-f]{8}", state["new"]) and (tmp_path / state["new"]).is_dir()
    assert re.fullmatch(r"\.pack\.previous-[0-9a-f]{8}", state["old"]) and not (tmp_path / state["old"]).exists()


@pytest.mark.parametrize("side", ["addon", "runtime"])
def test_a_journal_naming_other_folders_is_refused_by_both_sides(tmp_path, side):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "version.txt").write_text("keep")
    (tmp_path / ".pack.journal").write_text(json.dumps({"new": "../victim", "old": "victim"}))
    _, lock = sides()[side]
    with pytest.raises(Exception, match=r"\.pack\.journal: unreadable commit journal \(it names '\.\./victim'"):
        lock(tmp_path / "pack").acquire()
    assert (victim / "version.txt").read_text() == "keep"
