"""`sam` proposals: segment-anything's automatic mask generator with the CNOS reference settings."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..config import SAM_MODEL_TYPES, SamConfig
from ..errors import CnosError
from ..stages import Checkpoint, Option, StageSpec
from .base import Proposer
from .generator import GeneratorProposer

if TYPE_CHECKING:
    import torch

_SAM = "https://dl.fbaipublicfiles.com/segment_anything"


class SamProposer(GeneratorProposer):
    """SamAutomaticMaskGenerator of the model `sam` with the settings of `config`."""

    def __init__(self, sam: torch.nn.Module, config: SamConfig = SamConfig()):
        from segment_anything import SamAutomaticMaskGenerator

        super().__init__(SamAutomaticMaskGenerator(sam, output_mode="binary_mask", **config.generator_options()),
                         config)


def load_sam(model_type: str, checkpoint, device: str = "cpu") -> torch.nn.Module:
    """segment-anything's `model_type` architecture with the weights of `checkpoint`, loaded without unpickling."""
    from segment_anything import sam_model_registry

    from ..weights import load_state_dict_safely

    sam = sam_model_registry[model_type](checkpoint=None)
    state_dict = load_state_dict_safely(checkpoint)
    try:
        sam.load_state_dict(state_dict)
    except RuntimeError as error:
        summary = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CnosError(f"{checkpoint}: not a SAM {model_type} checkpoint ({summary})") from None
    return sam.to(device).eval()


def build_sam_proposer(weights=None, device: str = "cpu", config: SamConfig | None = None) -> Proposer:
    """SAM (ViT-H unless `config.model_type` says vit_l / vit_b); weights from a path or the cache."""
    from ..weights import resolve_checkpoint

    config = config or SamConfig()
    checkpoint = resolve_checkpoint(f"sam_{config.model_type}", weights)
    return SamProposer(load_sam(config.model_type, checkpoint, device), config)


SPEC = StageSpec(
    name="sam", build=build_sam_proposer, config=SamConfig,
    checkpoints={
        "sam_vit_h": Checkpoint("sam_vit_h_4b8939.pth", f"{_SAM}/sam_vit_h_4b8939.pth",
                                "a7bf3b02f3ebf1267aba913ff637d9a2d5c33d3173bb679e46d9f338c26f262e"),
        "sam_vit_l": Checkpoint("sam_vit_l_0b3195.pth", f"{_SAM}/sam_vit_l_0b3195.pth",
                                "3adcc4315b642a4d2101128f611684e8734c41232a17c648ed1693702a49a622"),
        "sam_vit_b": Checkpoint("sam_vit_b_01ec64.pth", f"{_SAM}/sam_vit_b_01ec64.pth",
                                "ec2df62732614e57411cdcf32a23ffdf28910380d03139ee0f4fcbe91eb8c912"),
    },
    options=(Option("--sam-model", "model_type", "SAM model of --proposals sam", SAM_MODEL_TYPES),),
)
