"""Session fixtures for the runtime tests: the EfficientNet-Lite0 descriptor and banks of the synthetic pack,
built once for every module that needs them (tests only read them)."""

import pytest
from helpers.synthetic_pack import write_pack
from helpers.synthetic_scene import OBJ_IDS

from cnos_runtime.bank import build_bank
from cnos_runtime.cli import main
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.pack import load_pack


@pytest.fixture(scope="session")
def lite0():
    """EfficientNet-Lite0 with its bundled ImageNet weights."""
    return build_descriptor("efficientnet_lite0")


@pytest.fixture(scope="session")
def bank(tmp_path_factory, lite0):
    """The Lite0 bank of a synthetic pack of OBJ_IDS (3 views each), in memory."""
    return build_bank(load_pack(write_pack(tmp_path_factory.mktemp("pack") / "pack", obj_ids=OBJ_IDS)), lite0,
                      progress=False)


@pytest.fixture(scope="session")
def bank_file(tmp_path_factory):
    """The same pack's Lite0 bank as `cnos bank` writes it."""
    folder = tmp_path_factory.mktemp("bank")
    out = folder / "lite0.safetensors"
    assert main(["bank", str(write_pack(folder / "pack", obj_ids=OBJ_IDS)), "--descriptor", "efficientnet_lite0",
                 "--out", str(out)]) == 0
    return out
