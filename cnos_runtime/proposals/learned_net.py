"""The learned proposer's network: the EfficientNet-Lite0 encoder with a light feature-pyramid decoder.

The encoder is split where training stops: `early` (stem and the stride 2-16 blocks, kept at their ImageNet
weights while training, so its features can be computed once per training image) and `late` (the stride 32
blocks) with the decoder, trained.

Input: RGB in [0, 1], [N, 3, H, W] with H and W multiples of 32. Output at stride 4, [N, 2, H/4, W/4]:
channel 0 the foreground logit (any object), channel 1 the logit of the instance's normalised interior
distance (distance to the instance's own boundary over its largest, 1 at its centre, 0 on its border and
outside), from which `learned.decode` cuts instances (deep-watershed style).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from efficientnet_lite_pytorch import EfficientNet
from torch import nn

STRIDES = (4, 8, 16, 32)  # the encoder levels the decoder reads
EARLY_STRIDES = (4, 8, 16)  # levels from the frozen early encoder
DECODER_CHANNELS = 64  # strides 8-32
FINE_CHANNELS = 32  # stride 4 and the head
OUTPUTS = 2  # foreground, interior distance
# EfficientNet-Lite was trained on (x - 127) / 128 of 0..255 pixels.
LITE_MEAN, LITE_STD = 127.0 / 255.0, 128.0 / 255.0


def _conv_bn_relu(cin: int, cout: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class ProposerNet(nn.Module):
    """Lite0 stem and blocks (its head and classifier dropped), FPN laterals and a stride-4 head."""

    def __init__(self):
        super().__init__()
        lite = EfficientNet.from_name("efficientnet-lite0")
        self.stem = nn.Sequential(lite._conv_stem, lite._bn0, lite._swish)
        self.blocks = lite._blocks
        with torch.no_grad():
            strides = self._block_strides()
        self.early_blocks = len([s for s in strides if s <= EARLY_STRIDES[-1]])
        channels = [self.blocks[max(i for i, s in enumerate(strides) if s == level)]._bn2.num_features
                    for level in STRIDES]
        self.laterals = nn.ModuleList(nn.Conv2d(c, DECODER_CHANNELS, 1) for c in channels[1:])
        self.smooth = nn.ModuleList(_conv_bn_relu(DECODER_CHANNELS, DECODER_CHANNELS) for _ in channels[1:])
        self.fine_lateral = nn.Conv2d(channels[0], FINE_CHANNELS, 1)
        self.fine_reduce = nn.Conv2d(DECODER_CHANNELS, FINE_CHANNELS, 1)
        self.head = nn.Sequential(_conv_bn_relu(FINE_CHANNELS, FINE_CHANNELS),
                                  nn.Conv2d(FINE_CHANNELS, OUTPUTS, 1))
        nn.init.constant_(self.head[-1].bias, -2.0)

    def _block_strides(self) -> list[int]:
        x = self.stem(torch.zeros(1, 3, 64, 64))
        strides = []
        for block in self.blocks:
            x = block(x)
            strides.append(64 // x.shape[-1])
        return strides

    def early(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The frozen part: the stride 4, 8 and 16 feature maps of RGB [N, 3, H, W] in [0, 1]."""
        size = x.shape[-1]
        by_stride = {}
        x = self.stem((x - LITE_MEAN) / LITE_STD)
        for block in self.blocks[:self.early_blocks]:
            x = block(x)
            by_stride[size // x.shape[-1]] = x
        return [by_stride[s] for s in EARLY_STRIDES]

    def late(self, f4: torch.Tensor, f8: torch.Tensor, f16: torch.Tensor) -> torch.Tensor:
        """The trained part: the logits [N, 2, H/4, W/4] from the early features."""
        size = f16.shape[-1] * 16
        by_stride = {8: f8, 16: f16}
        x = f16
        for block in self.blocks[self.early_blocks:]:
            x = block(x)
            by_stride[size // x.shape[-1]] = x
        y = None
        for level, stride in reversed(list(enumerate(STRIDES[1:]))):
            lateral = self.laterals[level](by_stride[stride])
            y = lateral if y is None else lateral + F.interpolate(y, size=lateral.shape[-2:], mode="nearest")
            y = self.smooth[level](y)
        y = self.fine_lateral(f4) + F.interpolate(self.fine_reduce(y), size=f4.shape[-2:], mode="bilinear",
                                                  align_corners=False)
        return self.head(y)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.late(*self.early(x))


def encoder_state(lite_state: dict) -> dict:
    """Lite0's ImageNet checkpoint keys renamed to ProposerNet's (stem, blocks); head and classifier dropped."""
    renamed = {}
    for key, value in lite_state.items():
        if key.startswith("_conv_stem."):
            renamed["stem.0." + key[len("_conv_stem."):]] = value
        elif key.startswith("_bn0."):
            renamed["stem.1." + key[len("_bn0."):]] = value
        elif key.startswith("_blocks."):
            renamed["blocks." + key[len("_blocks."):]] = value
    return renamed
