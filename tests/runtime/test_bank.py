"""Banks: built from a synthetic pack with real descriptors, one safetensors file, checked on load."""

import hashlib
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers.synthetic_pack import BOX_HALF_SIZES, COLOURS, edit_manifest, view_box, write_pack
from safetensors.torch import save_file

import cnos_runtime
from cnos_runtime import bank as bank_module
from cnos_runtime.bank import Bank, build_bank, load_bank, save_bank
from cnos_runtime.config import PreprocessConfig
from cnos_runtime.descriptors import RANDOM_WEIGHTS, build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.pack import load_pack
from cnos_runtime.preprocess import crop_proposals, crop_templates

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def vits14():
    """ViT-S/14 at its full width and patch grid with 2 of its 12 blocks: the bank reads only its outputs."""
    return build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=2)


@pytest.fixture
def pack(tmp_path):
    return load_pack(write_pack(tmp_path / "pack", obj_ids=(3, 5), views=3))


@pytest.fixture(scope="module")
def vits14_built(tmp_path_factory, vits14):
    """A pack like `pack` and its ViT-S bank, built once for the tests that only read them."""
    pack = load_pack(write_pack(tmp_path_factory.mktemp("vits14") / "pack", obj_ids=(3, 5), views=3))
    return pack, build_bank(pack, vits14, progress=False)


def test_build_bank_shapes_values_and_metadata(pack, vits14, capsys):
    bank = build_bank(pack, vits14, progress=True)
    assert "bank (dinov2_vits14)" in capsys.readouterr().err  # the tqdm bar
    assert bank.descriptors.shape == (2, 3, 384) and bank.obj_ids == [3, 5]
    for index, obj in enumerate(pack.objects):
        expected = vits14(crop_templates(obj.load_rgbs(), obj.load_masks()))
        torch.testing.assert_close(bank.descriptors[index], expected)
    assert bank.metadata == {
        "format": "cnos-descriptor-bank", "version": 2,
        "pack_sha256": pack.content_sha256(), "pack_path": str(pack.root.resolve()),
        "descriptor": "dinov2_vits14", "weights_sha256": vits14.weights_sha256, "descriptor_dim": 384,
        "input_size": 224, "package_version": cnos_runtime.__version__,
        "preprocess": {"size": 224, "template_background": "black", "query_background": "mask_after_norm",
                           "geometry": "cnos"},
        "patch_size": 14, "patch_dim": 384,
        "model_points": {"count": 2048, "seed": 0, "sampler": "trimesh.sample.sample_surface"},
        "models_sha256": {str(obj.obj_id): hashlib.sha256(obj.model_path.read_bytes()).hexdigest()
                          for obj in pack.objects},
        "obj_names": {str(obj.obj_id): obj.name for obj in pack.objects},
    }
    assert bank.preprocess_config == PreprocessConfig()


def test_sam6d_tensors_patches_rotations_and_points(vits14_built, vits14):
    pack, bank = vits14_built
    assert bank.patches.shape == (2, 3, 256, 384) and bank.patches.dtype == torch.float16
    for index, obj in enumerate(pack.objects):
        tokens = vits14.model.forward_features(crop_templates(obj.load_rgbs(), obj.load_masks()))[:, 1:]
        torch.testing.assert_close(bank.patches[index].float(), F.normalize(tokens, dim=-1), atol=2e-3, rtol=0)
        # Coverage of patch (row r, col c) = the share of its 14x14 pixels inside the mask crop, by hand.
        x0, y0, x1, y1 = view_box(index, 0, 64)
        crop = np.zeros((224, 224))
        scale = 224 / max(x1 - x0, y1 - y0)
        height, width = round((y1 - y0) * scale), round((x1 - x0) * scale)
        top, left = (224 - height) // 2, (224 - width) // 2
        crop[top:top + height, left:left + width] = 1
        expected = crop.reshape(16, 14, 16, 14).mean(axis=(1, 3)).ravel()
        np.testing.assert_allclose(bank.patch_coverage[index, 0].float().numpy(), expected, atol=1e-3)
        np.testing.assert_allclose(bank.rotations[index].numpy(), obj.poses[:, :3, :3], atol=1e-6)
    points = bank.model_points.numpy()
    assert points.shape == (2, 2048, 3)
    on_a_face = np.isclose(np.abs(points), BOX_HALF_SIZES, atol=1e-3).any(axis=2)
    assert on_a_face.all() and (np.abs(points) <= np.array(BOX_HALF_SIZES) + 1e-3).all()  # on the box surface
    assert points[0].std(axis=0).min() > 3  # spread over the surface, not one corner


def test_loaded_bank_reads_only_the_asked_templates(bank, tmp_path):
    loaded = load_bank(save_bank(bank, tmp_path / "bank.safetensors"))
    assert loaded.patches is None and loaded.path == tmp_path / "bank.safetensors"
    torch.testing.assert_close(loaded.patch_coverage, bank.patch_coverage)
    torch.testing.assert_close(loaded.model_points, bank.model_points)
    obj_index, view_index = torch.tensor([1, 0, 1]), torch.tensor([2, 1, 2])
    read = loaded.read_patches(obj_index, view_index)
    torch.testing.assert_close(read, bank.patches[obj_index, view_index].float())
    assert read.dtype == torch.float32 and read.shape == (3, 49, 1280)


def test_a_version_1_bank_works_for_cnos_and_is_refused_for_sam6d(bank, lite0, tmp_path):
    old = Bank(bank.descriptors, bank.obj_ids, {**bank.metadata, "version": 1})
    out = save_bank(old, tmp_path / "old.safetensors")
    loaded = load_bank(out, expected_descriptor=lite0)
    torch.testing.assert_close(loaded.descriptors, bank.descriptors)
    with pytest.raises(CnosError, match=r"old\.safetensors: bank \(version 1\) has no patch descriptors.*rebuild it "
                                        r"with `cnos bank PACK --descriptor efficientnet_lite0 --out BANK`"):
        loaded.check_sam6d(str(out))


def test_save_load_round_trip_is_one_file(vits14_built, vits14, tmp_path):
    bank = vits14_built[1]
    out = tmp_path / "banks" / "bank.safetensors"
    save_bank(bank, out)
    assert [p.name for p in out.parent.iterdir()] == ["bank.safetensors"]
    loaded = load_bank(out, expected_descriptor=vits14)
    torch.testing.assert_close(loaded.descriptors, bank.descriptors)
    assert loaded.obj_ids == [3, 5] and loaded.metadata == bank.metadata
    assert load_bank(out, expected_descriptor="dinov2_vits14").descriptor_name == "dinov2_vits14"


def test_other_descriptor_or_weights_are_refused(vits14_built, lite0, tmp_path):
    out = save_bank(vits14_built[1], tmp_path / "bank.safetensors")
    with pytest.raises(CnosError, match=r"bank\.safetensors: bank was built with descriptor 'dinov2_vits14', "
                                        r"not 'efficientnet_lite0'"):
        load_bank(out, expected_descriptor=lite0)
    with pytest.raises(CnosError, match="not 'dinov2_vitl14'"):
        load_bank(out, expected_descriptor="dinov2_vitl14")
    other_weights = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=1)
    other_weights.weights_sha256 = "f" * 64  # same architecture, other checkpoint
    expected = r"weights_sha256 is 'random-seed0' but the dinov2_vits14 descriptor has 'f{64}'"
    with pytest.raises(CnosError, match=expected):
        load_bank(out, expected_descriptor=other_weights)


def test_corrupt_and_foreign_files(tmp_path):
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes())
    with pytest.raises(CnosError, match=r"corrupt\.safetensors: not a readable bank file"):
        load_bank(corrupt)
    foreign = tmp_path / "weights.safetensors"
    save_file({"descriptors": torch.zeros(1, 2, 3)}, foreign)
    with pytest.raises(CnosError, match=r"weights\.safetensors: not an opencnos descriptor bank"):
        load_bank(foreign)
    save_file({"weight": torch.zeros(2)}, foreign, metadata={"format": "pt"})  # as timm / HF weights files
    with pytest.raises(CnosError, match=r"weights\.safetensors: not an opencnos descriptor bank"):
        load_bank(foreign)
    with pytest.raises(CnosError, match=r"absent\.safetensors: bank file not found"):
        load_bank(tmp_path / "absent.safetensors")


def test_truncated_bank_is_refused(bank, tmp_path):
    out = save_bank(bank, tmp_path / "bank.safetensors")
    out.write_bytes(out.read_bytes()[:-100])
    with pytest.raises(CnosError, match=r"bank\.safetensors: not a readable bank file"):
        load_bank(out)


def test_failed_write_keeps_previous_bank(bank, tmp_path, monkeypatch):
    out = save_bank(bank, tmp_path / "bank.safetensors")
    before = out.read_bytes()

    def crash(tensors, filename, metadata):
        open(filename, "wb").write(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(bank_module, "save_file", crash)
    with pytest.raises(KeyboardInterrupt):
        save_bank(bank, out)
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["bank.safetensors"]  # no temporary left


def test_uneven_views_and_empty_masks_are_refused(tmp_path, lite0):
    root = write_pack(tmp_path / "uneven", obj_ids=(1, 2), views=3)
    edit_manifest(root, lambda m: m["objects"][1].update(views=2))
    with pytest.raises(CnosError, match=r"different view counts \{1: 3, 2: 2\}"):
        build_bank(root, lite0, progress=False)
    root = write_pack(tmp_path / "empty", obj_ids=(1,), views=2)
    mask_path = root / "templates" / "000001" / "mask_visib" / "000001_000000.png"
    from PIL import Image
    Image.fromarray(np.zeros((64, 64), np.uint8)).save(mask_path)
    with pytest.raises(CnosError, match=r"000001/mask_visib/000001_000000\.png: template mask is empty"):
        build_bank(root, lite0, progress=False)


def test_lite0_bank_recognises_a_template_colour(tmp_path, lite0):
    """A proposal showing object k's colour matches object k best (real shipped weights). Uses the symmetric
    "black" query background: on these flat-colour objects the reference mask-after-norm crops score all
    objects alike (about 0.6-0.8), a known cost of the reference asymmetry."""
    pack = load_pack(write_pack(tmp_path / "pack", obj_ids=(1, 2, 3), views=3))
    bank = build_bank(pack, lite0, progress=False)
    for index in range(3):
        image = np.full((96, 128, 3), 128, np.uint8)  # grey scene, object placed off-centre
        image[30:60, 50:100] = COLOURS[index]
        mask = np.zeros((96, 128), bool)
        mask[30:60, 50:100] = True
        query = lite0(crop_proposals(image, mask[None], PreprocessConfig(query_background="black")))[0]
        scores = (bank.descriptors @ query).mean(dim=1)
        assert int(scores.argmax()) == index, scores


@pytest.mark.slow  # a `cnos bank` subprocess: imports torch and builds the bank again
def test_a_full_disk_names_the_bank_file_and_keeps_the_old_bank(pack, lite0, tmp_path):
    """`cnos bank` with the file size limited below the bank's size (what a full disk looks like to it)."""
    out = save_bank(build_bank(pack, lite0, progress=False), tmp_path / "existing.safetensors")
    before = out.read_bytes()
    limit = len(before) // 2

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = subprocess.run([sys.executable, "-m", "cnos_runtime.cli", "bank", str(pack.root), "--descriptor",
                           "efficientnet_lite0", "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300, preexec_fn=limited)
    assert done.returncode == 1, done.stderr
    (line,) = [line for line in done.stderr.replace("\r", "\n").splitlines() if "error" in line]
    assert line == (f"cnos bank: error: {out}: cannot be written (File too large; the disk is full or the file "
                    "size limit (ulimit -f) is reached); the previous existing.safetensors is unchanged")
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "existing.safetensors", "pack"]
