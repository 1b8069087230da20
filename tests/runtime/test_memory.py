import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from cnos_runtime import cli
from cnos_runtime.memory import HUGE_PAGES_VARIABLE, fix_mmap_threshold, huge_page_tensors

THP_SETTING = Path("/sys/kernel/mm/transparent_hugepage/enabled")


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_mmap_threshold_is_set_on_glibc():
    assert fix_mmap_threshold() is True
    assert fix_mmap_threshold.cache_info().currsize == 1  # once per process


def test_the_cnos_command_tunes_memory_before_running(monkeypatch, tmp_path, capsys):
    calls = []
    monkeypatch.setattr(cli, "tune_memory", lambda: calls.append("set"))
    assert cli.main(["bank", str(tmp_path / "missing"), "--out", str(tmp_path / "bank.safetensors")]) == 1
    assert calls == ["set"]
    assert "missing" in capsys.readouterr().err


def test_the_test_process_has_huge_page_tensors():
    """tests/conftest.py tunes memory as the `cnos` command does, before any tensor is made (THP_MEM_ALLOC_ENABLE=0
    set by the user turns it off)."""
    assert huge_page_tensors() is (os.environ[HUGE_PAGES_VARIABLE] != "0")


# (subprocess) Makes a tensor first if asked, tunes memory as the `cnos` command does, then makes 8 activations
# of 77 MB (a chunk of 16 crops, 96 channels at 112 x 112) and prints whether huge pages were in effect and the
# page faults the activations took.
HUGE_PAGES_CHILD = r"""
import json, resource, sys
import torch
if sys.argv[1] == "tensor-first":
    torch.zeros(4)
from cnos_runtime.memory import huge_page_tensors, tune_memory
tune_memory()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    torch.ones(16, 96, 112, 112)
print(json.dumps({"on": huge_page_tensors(), "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def huge_pages_child(order: str, **env: str) -> dict:
    environment = {key: value for key, value in os.environ.items() if key != HUGE_PAGES_VARIABLE} | env
    result = subprocess.run([sys.executable, "-c", HUGE_PAGES_CHILD, order], capture_output=True, text=True,
                            timeout=300, env=environment)
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # three subprocesses that import torch
def test_huge_page_tensors_cut_the_page_faults_and_a_users_setting_is_kept():
    tuned = huge_pages_child("tune-first")
    refused = huge_pages_child("tune-first", **{HUGE_PAGES_VARIABLE: "0"})
    late = huge_pages_child("tensor-first")  # PyTorch read the (unset) variable at its first tensor
    assert (tuned["on"], refused["on"], late["on"]) == (True, False, False)
    if THP_SETTING.exists() and "[never]" not in THP_SETTING.read_text():
        assert tuned["faults"] < refused["faults"] / 10, (tuned, refused)


# (subprocess) Segments a 640x480 and a 4000x3000 image with depth and sam6d scoring, the same 30 proposals, and
# prints how far the resident set grew during each call (VmHWM after a reset, minus VmRSS before), in MB.
DEPTH_SAM6D_CHILD = r"""
import json, sys
from dataclasses import asdict
from pathlib import Path
import numpy as np, torch
from cnos_runtime.bank import Bank
from cnos_runtime.config import MatchingConfig, PreprocessConfig, Sam6dConfig, SegmenterConfig
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.memory import tune_memory
from cnos_runtime.proposals import Proposals
from cnos_runtime.segmenter import Segmenter

def status_mb(key):
    line = next(line for line in Path("/proc/self/status").read_text().splitlines() if line.startswith(key))
    return int(line.split()[1]) / 1024

tune_memory()
count = 30
rng = np.random.default_rng(0)
small = torch.zeros(count, 480, 640, dtype=torch.bool)
for mask in small:
    h, w = int(rng.integers(30, 120)), int(rng.integers(40, 160))
    y, x = int(rng.integers(0, 480 - h)), int(rng.integers(0, 640 - w))
    mask[y:y + h, x:x + w] = True
descriptor = build_descriptor("efficientnet_lite0")
generator = torch.Generator().manual_seed(0)
objects, views, cells = 3, 12, descriptor.patch_grid ** 2
metadata = {"descriptor": descriptor.name, "weights_sha256": descriptor.weights_sha256, "version": 2,
            "input_size": descriptor.input_size, "descriptor_dim": descriptor.dim,
            "preprocess": asdict(PreprocessConfig())}
bank = Bank(torch.nn.functional.normalize(torch.randn(objects, views, descriptor.dim, generator=generator), dim=-1),
            [1, 2, 3], metadata, rotations=torch.linalg.qr(torch.randn(objects, views, 3, 3, generator=generator)).Q,
            model_points=(torch.rand(objects, 2048, 3, generator=generator) - 0.5) * 100,
            patch_coverage=torch.ones(objects, views, cells).half(),
            patches=torch.nn.functional.normalize(torch.randn(objects, views, cells, descriptor.patch_dim,
                                                              generator=generator), dim=-1).half())
config = SegmenterConfig(matching=MatchingConfig(threshold=0.0), scoring="sam6d",
                         sam6d=Sam6dConfig(semantic_threshold=0.0))
propose = lambda image, **context: Proposals.from_small_masks(small, torch.ones(count), image.shape[:2])
segmenter = Segmenter(bank, propose, descriptor, config)

def growth(height, width):
    K = np.array([[0.9 * width, 0, (width - 1) / 2], [0, 0.9 * width, (height - 1) / 2], [0, 0, 1]])
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = np.full((height, width), 600, np.float32)
    before = status_mb("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # the peak (VmHWM) starts again from the current RSS
    detections = segmenter.segment(image, depth=depth, K=K)
    assert len(detections) > 0 and set(detections.formulas) == {"(semantic + appearance + geometric * visible) / "
                                                               "(2 + visible)"}
    return status_mb("VmHWM") - before

growth(480, 640)  # warm-up: lazy imports, the allocator's first arenas
print(json.dumps({"small_mb": growth(480, 640), "big_mb": growth(3000, 4000)}))
"""


@pytest.mark.slow  # about 25 CPU-seconds
@pytest.mark.skipif(platform.system() != "Linux", reason="reads /proc/self")
def test_depth_and_sam6d_on_a_big_image_allocate_nothing_image_sized_per_proposal():
    """The same 30 proposals on a 12 MP image instead of 0.3 MP: the extra peak is the image's copies and
    depth (36 + 36 + 48 MB), not 30 full-size masks (360 MB, each time they are expanded) nor the float64 point
    terms of a geometric score over the whole image (400 MB and more); the descriptors' activations, the same
    for both sizes, cancel out."""
    import json
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", DEPTH_SAM6D_CHILD], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert figures["big_mb"] - figures["small_mb"] < 250, figures
