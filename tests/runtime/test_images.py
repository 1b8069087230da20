"""load_rgb: every channel layout and bit depth becomes uint8 RGB; bad files raise CnosError naming them."""

import cv2
import numpy as np
import pytest
from PIL import Image

from cnos_runtime.errors import CnosError
from cnos_runtime.images import load_rgb

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(12, 17, 3), dtype=np.uint8)


def test_rgb_png_round_trips(tmp_path):
    path = tmp_path / "rgb.png"
    Image.fromarray(RGB).save(path)
    loaded = load_rgb(path)
    assert loaded.dtype == np.uint8 and loaded.shape == (12, 17, 3)
    np.testing.assert_array_equal(loaded, RGB)


def test_rgba_drops_alpha(tmp_path):
    rgba = np.dstack([RGB, np.zeros((12, 17), np.uint8)])  # fully transparent: colour must survive
    path = tmp_path / "rgba.png"
    Image.fromarray(rgba, "RGBA").save(path)
    np.testing.assert_array_equal(load_rgb(path), RGB)


def test_16_bit_rgb_is_scaled(tmp_path):
    rgb16 = (RGB.astype(np.uint16) * 257)  # exact 16-bit image of the 8-bit values
    rgb16[0, 0] = (65535, 0, 32896)  # 32896 / 257 = 128.0
    path = tmp_path / "rgb16.png"
    cv2.imwrite(str(path), cv2.cvtColor(rgb16, cv2.COLOR_RGB2BGR))
    loaded = load_rgb(path)
    expected = RGB.copy()
    expected[0, 0] = (255, 0, 128)
    np.testing.assert_array_equal(loaded, expected)


@pytest.mark.parametrize("bits", [8, 16])
def test_greyscale_is_expanded(tmp_path, bits):
    grey = RGB[..., 0]
    path = tmp_path / f"grey{bits}.png"
    if bits == 8:
        Image.fromarray(grey, "L").save(path)
    else:
        cv2.imwrite(str(path), grey.astype(np.uint16) * 257)
    loaded = load_rgb(path)
    assert loaded.shape == (12, 17, 3)
    for channel in range(3):
        np.testing.assert_array_equal(loaded[..., channel], grey)


def test_grey_alpha_is_expanded(tmp_path):
    grey = RGB[..., 1]
    path = tmp_path / "la.png"
    Image.fromarray(np.dstack([grey, np.full_like(grey, 7)]), "LA").save(path)
    loaded = load_rgb(path)
    np.testing.assert_array_equal(loaded, np.repeat(grey[..., None], 3, axis=2))


def test_empty_file_names_file(tmp_path):
    path = tmp_path / "empty.png"
    path.write_bytes(b"")
    with pytest.raises(CnosError, match=r"empty\.png.*0 bytes"):
        load_rgb(path)


def test_corrupt_file_names_file(tmp_path):
    path = tmp_path / "corrupt.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(RNG.integers(0, 256, 200, dtype=np.uint8)))
    with pytest.raises(CnosError, match=r"corrupt\.png.*not a readable image"):
        load_rgb(path)


def test_missing_file_names_file(tmp_path):
    with pytest.raises(CnosError, match=r"nothere\.jpg.*not found"):
        load_rgb(tmp_path / "nothere.jpg")


def test_real_photos_match_an_independent_decoder(shared_real):
    for path in (shared_real / "cnos_demo" / "bba_sauce_rgb.png", shared_real / "lm_example" / "rgb.png"):
        with Image.open(path) as image:
            expected = np.asarray(image.convert("RGB"))
        loaded = load_rgb(path)
        assert loaded.shape == (480, 640, 3)
        np.testing.assert_array_equal(loaded, expected)


def test_real_16_bit_depth_is_scaled(shared_real):
    path = shared_real / "lm_example" / "depth.png"
    with Image.open(path) as image:
        raw = np.asarray(image).astype(np.int64)
    assert raw.max() > 255  # really 16-bit
    loaded = load_rgb(path)
    np.testing.assert_array_equal(loaded[..., 0], np.round(raw * 255 / 65535).astype(np.uint8))
