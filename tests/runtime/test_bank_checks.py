"""Banks refused on load: stale against their pack, non-finite descriptors; errors name the bank's file."""

import dataclasses
import shutil
from pathlib import Path

import pytest
import torch
from helpers.synthetic_pack import write_pack

from cnos_runtime.bank import Bank, build_bank, load_bank, save_bank
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import build_proposer
from cnos_runtime.segmenter import Segmenter


@pytest.fixture(scope="module")
def built_once(tmp_path_factory, lite0):
    """One pack and its Lite0 bank, built once for the module (tests get their own copies)."""
    pack = write_pack(tmp_path_factory.mktemp("bank_checks") / "pack", obj_ids=(1, 2), views=2, size=32)
    return pack, build_bank(pack, lite0, progress=False)


@pytest.fixture
def built(tmp_path, built_once):
    """A copy of the pack and its bank, saved: the bank records the copy, so a test may change either."""
    pack = Path(shutil.copytree(built_once[0], tmp_path / "pack"))
    bank = dataclasses.replace(built_once[1], descriptors=built_once[1].descriptors.clone(),
                               metadata={**built_once[1].metadata, "pack_path": str(pack.resolve())})
    return pack, save_bank(bank, tmp_path / "bank.safetensors"), bank


def test_a_bank_whose_pack_changed_is_stale(built):
    pack, bank_path, _ = built
    assert load_bank(bank_path).obj_ids == [1, 2]
    shutil.copyfile(pack / "templates" / "000002" / "rgb" / "000000.png",
                    pack / "templates" / "000001" / "rgb" / "000000.png")  # obj 1 replaced
    with pytest.raises(CnosError) as error:
        load_bank(bank_path)
    assert str(error.value) == (f"{bank_path}: bank is stale, its pack {pack.resolve()} changed after it was built; "
                                f"rebuild it with: cnos bank {pack.resolve()} --descriptor efficientnet_lite0 "
                                f"--out {bank_path}")


def test_a_bank_whose_pack_is_gone_still_loads(built):
    pack, bank_path, _ = built
    shutil.rmtree(pack)
    assert load_bank(bank_path).obj_ids == [1, 2]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_descriptors_are_refused(built, value):
    _, bank_path, bank = built
    bank.descriptors[1, 0, 5] = value
    save_bank(bank, bank_path)
    with pytest.raises(CnosError, match=r"bank\.safetensors: 1 descriptors hold NaN or infinite values "
                                        r"\(objects \[2\]\); rebuild the bank"):
        load_bank(bank_path)


def test_a_weights_mismatch_names_the_bank_file(built):
    _, bank_path, _ = built
    other = build_descriptor("efficientnet_lite0")
    other.weights_sha256 = "f" * 64
    with pytest.raises(CnosError, match=rf"^{bank_path}: bank weights_sha256 is '[0-9a-f]{{64}}' but"):
        Segmenter(load_bank(bank_path), build_proposer("classical"), other)
    in_memory = Bank(torch.zeros(1, 1, 1280), [1], {"descriptor": "efficientnet_lite0"})
    with pytest.raises(CnosError, match="^the bank: bank weights_sha256 is None"):
        in_memory.check_descriptor(other)
