"""Descriptor registry: `build_descriptor(name, weights=None, device="cpu", **options)` by name, segment-anything
style. A descriptor (`base.Descriptor`) maps preprocessed crops [B, 3, S, S] to one vector each.

As the proposers (see `cnos_runtime.proposals`), each descriptor module defines its `SPEC` (or `SPECS`, one per
model size), a `cnos_runtime.stages.StageSpec`: `DESCRIPTORS` (name -> StageSpec) is found from this
package's modules, which import torch and timm only inside their functions, so listing the names stays cheap.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import CnosError
from ..stages import discover
from .base import RANDOM_WEIGHTS, Descriptor

DEFAULT_DESCRIPTOR = "dinov2_vitl14"

DESCRIPTORS = discover(__name__, __path__)


def build_descriptor(name: str = DEFAULT_DESCRIPTOR, weights: str | Path | None = None, device: str = "cpu",
                     **options) -> Descriptor:
    """Build the named descriptor; `weights` is a checkpoint path, None (default source) or RANDOM_WEIGHTS;
    `options` go to its builder (`chunk_size`, or timm overrides such as `depth` for DINOv2)."""
    if name not in DESCRIPTORS:
        raise CnosError(f"unknown descriptor {name!r}; choose one of {', '.join(DESCRIPTORS)}")
    return DESCRIPTORS[name].build(weights=weights, device=device, **options)


__all__ = ["DEFAULT_DESCRIPTOR", "DESCRIPTORS", "RANDOM_WEIGHTS", "Descriptor", "build_descriptor"]
