"""The full-size [N, H, W] stack of cropped masks, for tests that compare masks with full-size truth (the
runtime never builds it)."""

import torch


def full_masks(regions) -> torch.Tensor:
    """Bool [N, H, W] of a MaskRegions."""
    if len(regions) == 0:
        return torch.zeros((0, *regions.size), dtype=torch.bool)
    return torch.stack([regions.full(index) for index in range(len(regions))])
