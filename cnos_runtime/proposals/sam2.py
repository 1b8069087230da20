"""`sam2` proposals: the sam2 package's automatic mask generator (SAM 2.1 hiera) with the CNOS SAM settings."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..config import SAM2_MODEL_TYPES, Sam2Config
from ..errors import CnosError
from ..stages import Checkpoint, Option, StageSpec
from .base import Proposer
from .generator import GeneratorProposer

if TYPE_CHECKING:
    import torch

# model type -> the sam2 package's Hydra config
SAM2_CONFIGS = {
    "hiera_t": "configs/sam2.1/sam2.1_hiera_t.yaml",
    "hiera_s": "configs/sam2.1/sam2.1_hiera_s.yaml",
    "hiera_b+": "configs/sam2.1/sam2.1_hiera_b+.yaml",
    "hiera_l": "configs/sam2.1/sam2.1_hiera_l.yaml",
}
_SAM2 = "https://dl.fbaipublicfiles.com/segment_anything_2/092824"


class Sam2Proposer(GeneratorProposer):
    """SAM2AutomaticMaskGenerator of `model` with the settings of `config`."""

    def __init__(self, model: torch.nn.Module, config: Sam2Config = Sam2Config()):
        from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator

        generator = SAM2AutomaticMaskGenerator(model, output_mode="binary_mask", **config.generator_options())
        side = model.image_size  # the predictor assumes 1024 px; its feature sizes follow the model's input
        generator.predictor._bb_feat_sizes = [(side // 4, side // 4), (side // 8, side // 8), (side // 16, side // 16)]
        super().__init__(generator, config)


def _listing(keys: list[str], limit: int = 4) -> str:
    return f"{', '.join(keys[:limit])}{', ...' if len(keys) > limit else ''} ({len(keys)})"


def build_sam2_model(model_type: str, device: str = "cpu", image_size: int | None = None) -> torch.nn.Module:
    """The SAM 2.1 `model_type` architecture from the sam2 package's config, random weights; `image_size`
    overrides its 1024 px input (same weights, e.g. 256 for fast tests)."""
    from sam2.build_sam import build_sam2

    if model_type not in SAM2_CONFIGS:
        raise CnosError(f"unknown SAM 2 model {model_type!r}; expected one of {', '.join(SAM2_CONFIGS)}")
    overrides = [] if image_size is None else [f"++model.image_size={image_size}"]
    return build_sam2(SAM2_CONFIGS[model_type], ckpt_path=None, device=device, hydra_overrides_extra=overrides)


def load_sam2(model_type: str, checkpoint, device: str = "cpu", image_size: int | None = None) -> torch.nn.Module:
    """SAM 2.1 `model_type` with the weights of an official checkpoint (`{"model": state_dict}`, as Meta
    publishes them) or a safetensors file of the same keys, loaded without unpickling."""
    from ..weights import load_state_dict_safely

    model = build_sam2_model(model_type, "cpu", image_size)
    state = load_state_dict_safely(checkpoint)
    state = state["model"] if isinstance(state.get("model"), dict) else state
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as error:  # shape mismatches
        raise CnosError(f"{checkpoint}: not a SAM 2 {model_type} checkpoint ({str(error).splitlines()[-1].strip()})") \
            from None
    if result.missing_keys or result.unexpected_keys:
        raise CnosError(f"{checkpoint}: not a SAM 2 {model_type} checkpoint: missing keys "
                        f"{_listing(result.missing_keys)}; unexpected keys {_listing(result.unexpected_keys)}")
    return model.to(device).eval()


def build_sam2_proposer(weights=None, device: str = "cpu", config: Sam2Config | None = None) -> Proposer:
    """SAM 2.1 (hiera large unless `config.model_type` says hiera_t / hiera_s / hiera_b+); weights from a
    path or the cache."""
    from ..weights import resolve_checkpoint

    config = config or Sam2Config()
    checkpoint = resolve_checkpoint(f"sam2_{config.model_type}", weights)
    return Sam2Proposer(load_sam2(config.model_type, checkpoint, device), config)


# SAM 2.1 (facebookresearch/sam2 checkpoints/download_ckpts.sh); digests = Hugging Face's LFS sha256 of
# facebook/sam2.1-hiera-* (the same files), as pinned by independent projects.
SPEC = StageSpec(
    name="sam2", build=build_sam2_proposer, config=Sam2Config,
    checkpoints={
        "sam2_hiera_t": Checkpoint("sam2.1_hiera_tiny.pt", f"{_SAM2}/sam2.1_hiera_tiny.pt",
                                   "7402e0d864fa82708a20fbd15bc84245c2f26dff0eb43a4b5b93452deb34be69"),
        "sam2_hiera_s": Checkpoint("sam2.1_hiera_small.pt", f"{_SAM2}/sam2.1_hiera_small.pt",
                                   "6d1aa6f30de5c92224f8172114de081d104bbd23dd9dc5c58996f0cad5dc4d38"),
        "sam2_hiera_b+": Checkpoint("sam2.1_hiera_base_plus.pt", f"{_SAM2}/sam2.1_hiera_base_plus.pt",
                                    "a2345aede8715ab1d5d31b4a509fb160c5a4af1970f199d9054ccfb746c004c5"),
        "sam2_hiera_l": Checkpoint("sam2.1_hiera_large.pt", f"{_SAM2}/sam2.1_hiera_large.pt",
                                   "2647878d5dfa5098f2f8649825738a9345572bae2d4350a2468587ece47dd318"),
    },
    options=(Option("--sam2-model", "model_type", "SAM 2.1 model of --proposals sam2", SAM2_MODEL_TYPES),),
)
