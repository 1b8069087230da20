"""A real photo: the offline chain finds the scanned BBQ-sauce bottle where the published CNOS result does.

The reference is CNOS's own result for this photo (SAM + DINOv2 ViT-L, `reference_result.png`): its right half
is the photo in grey with the bottle's mask in green, so the published mask is read back from the colour.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

bpy = pytest.importorskip("bpy")
pytest.importorskip("torch")

from blender_addon.core.config import OnboardConfig  # noqa: E402
from blender_addon.core.onboard import onboard  # noqa: E402
from cnos_runtime.cli import main as cnos  # noqa: E402


def published_mask(reference: np.ndarray) -> np.ndarray:
    """The green overlay of the right half: green well above red and blue, where the grey photo has them equal."""
    right = reference[:, reference.shape[1] // 2:].astype(int)
    green = right[..., 1] - np.maximum(right[..., 0], right[..., 2]) > 40
    return ndimage.binary_fill_holes(ndimage.binary_closing(green, iterations=2))


def test_bottle_found_as_published(shared_real, tmp_path):
    demo = shared_real / "cnos_demo"
    bpy.ops.wm.read_factory_settings(use_empty=True)
    pack = onboard([demo / "hope_000002.ply"], tmp_path / "pack", OnboardConfig(views=12, resolution=160))
    bank = tmp_path / "bank.safetensors"
    assert cnos(["bank", str(pack), "--descriptor", "efficientnet_lite0", "--out", str(bank)]) == 0
    results = tmp_path / "results.json"
    assert cnos(["segment", str(demo / "bba_sauce_rgb.png"), "--bank", str(bank), "--proposals", "classical",
                 "--out", str(results)]) == 0

    from pycocotools import mask as mask_utils

    top = max(json.loads(results.read_text()), key=lambda detection: detection["score"])
    rle = top["segmentation"]
    ours = mask_utils.decode(mask_utils.frPyObjects(rle, *rle["size"])).astype(bool)
    reference = published_mask(np.asarray(Image.open(demo / "reference_result.png").convert("RGB")))
    assert reference.shape == ours.shape and reference.sum() > 5000  # the overlay was found
    iou = (ours & reference).sum() / (ours | reference).sum()
    # Measured 0.83 with these settings (the mask misses the cap's rim); picking the cheese shaker beside it
    # would give 0.
    assert iou >= 0.7, iou
