"""How a detection is scored: `cnos` (the semantic score alone, CNOS) or `sam6d` (SAM-6D's ISM scores).

`sam6d` follows SAM-6D's instance segmentation model (Lin et al., "SAM-6D", CVPR 2024; JiehongLin/SAM-6D,
`SAM-6D/Instance_Segmentation_Model/model/detector.py`, `model/loss.py`, `model/utils.py`): besides the
semantic score it compares masked patch descriptors with those of the best template (appearance, visible
ratio) and, with depth, the box of the object's model placed at the proposal's depth (geometric).

Every scorer is a `base.Scorer`, built by `build_scorer(name, bank, descriptor, config)` (config: the
SegmenterConfig); as the proposers (see `cnos_runtime.proposals`), each is one module of this package with a
`SPEC` (`cnos_runtime.stages.StageSpec`; `build(bank, descriptor, config)`, `uses_depth` when it reads depth),
and `SCORERS` (name -> StageSpec) is found from the modules.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..errors import CnosError
from ..stages import discover

if TYPE_CHECKING:
    from ..config import SegmenterConfig
    from .base import Scorer

SCORERS = discover(__name__, __path__)


def build_scorer(name: str, bank, descriptor, config: SegmenterConfig) -> Scorer:
    """The named scorer of the bank's templates for `descriptor`'s descriptors."""
    if name not in SCORERS:
        raise CnosError(f"unknown scoring {name!r}; choose one of {', '.join(SCORERS)}")
    return SCORERS[name].build(bank, descriptor, config)
