"""DINOv2 ViT-S/B/L/G-14 through timm; the descriptor is `x_norm_clstoken` (final norm on the cls token), the
patch descriptors are `x_norm_patchtokens` (16x16 patches of 14 px at 224 px, as SAM-6D's appearance score).

Official Meta checkpoints (`dinov2_vitl14_pretrain.pth`: `cls_token`, `pos_embed` at 37x37, `mask_token`,
`blocks.N.ls1.gamma`, ViT-G's `mlp.w12`/`mlp.w3`) and timm checkpoints are both converted by timm's own
`checkpoint_filter_fn` (drops `mask_token`, renames the SwiGLU weights). `pos_embed` is first resampled to the
16x16 grid of a 224x224 input exactly as DINOv2's `interpolate_pos_encoding` does at run time (bicubic, scale
factor (16 + 0.1) / 37), so the features equal those of the reference torch.hub model at 224 px.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import CnosError
from ..stages import Checkpoint, StageSpec
from .base import RANDOM_SEED, RANDOM_WEIGHTS, Descriptor, seeded

if TYPE_CHECKING:
    import torch

TIMM_MODELS = {
    "dinov2_vits14": "vit_small_patch14_dinov2",
    "dinov2_vitb14": "vit_base_patch14_dinov2",
    "dinov2_vitl14": "vit_large_patch14_dinov2",
    "dinov2_vitg14": "vit_giant_patch14_dinov2",
}
INPUT_SIZE = 224


class DinoV2Descriptor(Descriptor):
    def features(self, batch: torch.Tensor) -> torch.Tensor:
        return self.model.forward_features(batch)[:, 0]  # normed tokens; index 0 = cls

    def features_and_patches(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`x_norm_clstoken` and `x_norm_patchtokens` (the final norm applies to every token)."""
        tokens = self.model.forward_features(batch)
        return tokens[:, 0], tokens[:, self.model.num_prefix_tokens:]


def _listing(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return f"{shown}{', ...' if len(keys) > limit else ''} ({len(keys)})"


def resample_pos_embed_as_dinov2(pos_embed: torch.Tensor, grid: int) -> torch.Tensor:
    """[1, 1 + M*M, C] -> [1, 1 + grid*grid, C] with the formula of DINOv2's `interpolate_pos_encoding`."""
    import torch
    import torch.nn.functional as F

    old = math.isqrt(pos_embed.shape[1] - 1)
    if old == grid:
        return pos_embed
    patches = pos_embed[:, 1:].float().reshape(1, old, old, -1).permute(0, 3, 1, 2)
    scale = (grid + 0.1) / old  # DINOv2 adds 0.1 "to avoid floating point error in the interpolation"
    patches = F.interpolate(patches, scale_factor=(scale, scale), mode="bicubic")
    patches = patches.permute(0, 2, 3, 1).reshape(1, grid * grid, -1)
    return torch.cat([pos_embed[:, :1].float(), patches], dim=1).to(pos_embed.dtype)


def load_dinov2_weights(model: torch.nn.Module, path: Path, name: str) -> None:
    """Load a Meta or timm DINOv2 checkpoint into `model`; any key or shape mismatch raises CnosError."""
    from timm.models.vision_transformer import checkpoint_filter_fn

    from ..weights import load_state_dict_safely

    state = dict(load_state_dict_safely(path))
    try:
        if "pos_embed" in state:
            state["pos_embed"] = resample_pos_embed_as_dinov2(state["pos_embed"], model.patch_embed.grid_size[0])
        state = checkpoint_filter_fn(state, model)  # mask_token, SwiGLU names; pos_embed already fits
        result = model.load_state_dict(state, strict=False)
    except (RuntimeError, KeyError, IndexError, ValueError, TypeError, AttributeError) as error:
        raise CnosError(f"{path}: checkpoint does not fit {name}: {str(error).strip().splitlines()[0]}") from None
    if result.missing_keys or result.unexpected_keys:
        raise CnosError(
            f"{path}: checkpoint does not fit {name}: missing keys {_listing(result.missing_keys)}; "
            f"unexpected keys {_listing(result.unexpected_keys)}"
        )


def build_dinov2(name: str, weights: str | Path | None = None, device: str = "cpu", chunk_size: int = 16,
                 **model_overrides) -> DinoV2Descriptor:
    """`weights`: a checkpoint path, None (the cache, downloading if needed) or RANDOM_WEIGHTS.

    `model_overrides` go to `timm.create_model` (e.g. `depth=2` for a small model of the same class).
    """
    import timm

    from ..weights import resolve_checkpoint, sha256_file

    if name not in TIMM_MODELS:
        raise CnosError(f"unknown DINOv2 variant {name!r}; known: {', '.join(TIMM_MODELS)}")
    with seeded():
        # init_values=1.0 as Meta's hub builds them: random weights then mix their input instead of being
        # near-identity (timm's 1e-5 LayerScale init); loaded checkpoints overwrite gamma anyway.
        model = timm.create_model(TIMM_MODELS[name], pretrained=False, img_size=INPUT_SIZE, num_classes=0,
                                  **{"init_values": 1.0, **model_overrides})
    if weights == RANDOM_WEIGHTS:
        weights_sha256 = f"random-seed{RANDOM_SEED}"
    else:
        path = resolve_checkpoint(name, weights)
        load_dinov2_weights(model, path, name)
        weights_sha256 = sha256_file(path)
    return DinoV2Descriptor(name, model, model.num_features, weights_sha256, device, chunk_size, INPUT_SIZE,
                            patch_size=model.patch_embed.patch_size[0])


_DINOV2 = "https://dl.fbaipublicfiles.com/dinov2"
# Meta publishes no checksums; these digests of the official files agree across many independent projects
# that pin them (e.g. refiners' DINOv2 conversion scripts).
_DIGESTS = {
    "vits14": "b938bf1bc15cd2ec0feacfe3a1bb553fe8ea9ca46a7e1d8d00217f29aef60cd9",
    "vitb14": "0b8b82f85de91b424aded121c7e1dcc2b7bc6d0adeea651bf73a13307fad8c73",
    "vitl14": "d5383ea8f4877b2472eb973e0fd72d557c7da5d3611bd527ceeb1d7162cbf428",
    "vitg14": "baf8467e50af277596bbbafa06887c177ee899ab46033649c383577d7e9309d3",
}


def _spec(variant: str) -> StageSpec:
    name, filename = f"dinov2_{variant}", f"dinov2_{variant}_pretrain.pth"
    checkpoint = Checkpoint(filename, f"{_DINOV2}/{name}/{filename}", _DIGESTS[variant])
    return StageSpec(name=name, build=functools.partial(build_dinov2, name), checkpoints={name: checkpoint})


SPECS = tuple(_spec(variant) for variant in _DIGESTS)
