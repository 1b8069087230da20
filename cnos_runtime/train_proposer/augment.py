"""Sensor effects drawn at random on a rendered image: what differs in a real (Kinect v1 class) camera.

White balance and exposure errors, low dynamic range (clipped highlights, lifted or crushed shadows, a
gamma), colour saturation, defocus or motion blur, downsampling (a soft Bayer image), shot and read noise,
and JPEG compression.
"""

from __future__ import annotations

import cv2
import numpy as np


def sensor_augment(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A degraded copy of a uint8 HxWx3 RGB image."""
    x = rgb.astype(np.float32) / 255.0
    x *= rng.uniform(0.75, 1.25, 3).astype(np.float32)  # white balance
    x *= np.float32(rng.uniform(0.5, 1.7))  # exposure
    if rng.random() < 0.7:  # low dynamic range: contrast about mid-grey, gamma
        x = (x - 0.5) * np.float32(rng.uniform(0.6, 1.3)) + 0.5 + np.float32(rng.uniform(-0.1, 0.1))
        x = np.clip(x, 0, 1) ** np.float32(rng.uniform(0.7, 1.4))
    if rng.random() < 0.5:  # saturation
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * np.float32(rng.uniform(0.3, 1.3))
    x = np.clip(x, 0, 1)
    height, width = x.shape[:2]
    blur = rng.random()
    if blur < 0.35:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.5)))
    elif blur < 0.5:
        length = int(rng.integers(3, 8))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        rotation = cv2.getRotationMatrix2D((length / 2 - 0.5, length / 2 - 0.5), float(rng.uniform(0, 180)), 1)
        kernel = cv2.warpAffine(kernel, rotation, (length, length))
        x = cv2.filter2D(x, -1, kernel / max(float(kernel.sum()), 1e-6))
    elif blur < 0.75:
        factor = rng.uniform(1.3, 2.5)
        small = cv2.resize(x, (max(8, int(width / factor)), max(8, int(height / factor))), interpolation=cv2.INTER_AREA)
        x = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
    sigma_read, shot = rng.uniform(0, 0.04), rng.uniform(0, 0.03)
    noise = rng.standard_normal(x.shape).astype(np.float32)
    x = x + noise * np.sqrt(sigma_read ** 2 + shot ** 2 * x).astype(np.float32)
    out = np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        ok, encoded = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 95))])
        if ok:
            out = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(out)
