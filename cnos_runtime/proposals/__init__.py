"""Proposer registry: `build_proposer(name, weights=None, device="cpu", config=None)` by name.

A proposer is a `Proposer` (`proposals.base`): `proposer(image uint8 HxWx3, **context) -> Proposals` (see
`cnos_runtime.masks`), masks at the image's full resolution, kept cropped to their boxes. The context may hold
`depth` (float32 HxW, mm, 0 = missing) and `K` (3x3), or `scene_id` and `image_id`; a proposer takes what it
uses and ignores the rest.

Adding a proposer is adding one module here (and its test), nothing else. The module defines
`SPEC = StageSpec(...)` (`cnos_runtime.stages`), for example:

    SPEC = StageSpec(
        name="mine",                          # --proposals mine, build_proposer("mine")
        build=build_my_proposer,              # build(weights=None, device="cpu", config=None) -> Proposer
        config=MyConfig,                      # frozen dataclass with the method's defaults
        needs_depth=False,                    # True: refuses to run without depth and K
        checkpoints={"mine_v1": Checkpoint(filename, url, sha256)},  # weights.resolve_checkpoint("mine_v1")
        options=(Option("--mine-model", "model_type", "help", choices),),  # CLI flag -> config field
    )

`PROPOSERS` (name -> StageSpec) is found from the modules of this package, so the CLI's `--proposals`
choices and options, the weights table, the settings `--resume` compares (the config built, as JSON) and the
Segmenter's depth check follow. A module here imports only light modules at its top (the standard library,
numpy, `config`, `errors`, `stages`, this package's light helpers); torch, `masks` and the model libraries load
inside its functions, so that `cnos --help` stays fast. Modules without a SPEC (helpers) are skipped.
"""

from __future__ import annotations

from typing import Any

from ..errors import CnosError
from ..lazy import lazy_exports
from ..stages import discover
from .base import Proposer, check_image, resize_to_width

DEFAULT_PROPOSER = "sam"

PROPOSERS = discover(__name__, __path__)


def build_proposer(name: str = DEFAULT_PROPOSER, weights: Any = None, device: str = "cpu",
                   config: Any = None, **options: Any) -> Proposer:
    """Build the named proposer: `config` is its config dataclass (None = defaults); `options` go to its
    builder."""
    if name not in PROPOSERS:
        raise CnosError(f"unknown proposer {name!r}; choose one of {', '.join(PROPOSERS)}")
    return PROPOSERS[name].build(weights=weights, device=device, config=config, **options)


__getattr__ = lazy_exports(__name__, {name: "cnos_runtime.masks" for name in (
    "Proposals", "boxes_from_masks", "mask_areas", "masks_to_size")})

__all__ = ["DEFAULT_PROPOSER", "PROPOSERS", "Proposals", "Proposer", "boxes_from_masks", "build_proposer",
           "check_image", "mask_areas", "masks_to_size", "resize_to_width"]
