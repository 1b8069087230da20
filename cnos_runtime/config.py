"""Typed configurations with the CNOS reference defaults (see shared/design/architecture.md).

Each stage appends its own dataclass here; one config per concern.
"""

from __future__ import annotations

from dataclasses import dataclass

TEMPLATE_BACKGROUNDS = ("black",)
QUERY_BACKGROUNDS = ("mask_after_norm", "black")


@dataclass(frozen=True)
class PreprocessConfig:
    """How mask crops become descriptor inputs.

    size: side of the square network input (224 in CNOS).
    template_background: "black" = template pixels outside the mask are 0 before ImageNet normalisation
        (the reference; templates are rendered over black anyway).
    query_background: "mask_after_norm" = the reference CNOS behaviour, the normalised crop is multiplied by
        the mask so background is 0 in normalised space; "black" = background set to black before
        normalisation, the same as templates (symmetric alternative).
    """

    size: int = 224
    template_background: str = "black"
    query_background: str = "mask_after_norm"

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"PreprocessConfig.size must be positive, got {self.size}")
        if self.template_background not in TEMPLATE_BACKGROUNDS:
            raise ValueError(
                f"PreprocessConfig.template_background must be one of {TEMPLATE_BACKGROUNDS}, "
                f"got {self.template_background!r}"
            )
        if self.query_background not in QUERY_BACKGROUNDS:
            raise ValueError(
                f"PreprocessConfig.query_background must be one of {QUERY_BACKGROUNDS}, "
                f"got {self.query_background!r}"
            )
