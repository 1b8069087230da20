"""The descriptor interface: a network that turns [N, 3, S, S] normalised crops into L2-normalised [N, C]."""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from typing import TYPE_CHECKING

from ..errors import CnosError

if TYPE_CHECKING:
    import torch

RANDOM_WEIGHTS = "random"  # pass as `weights` for a seeded random initialisation (tests, timing)
RANDOM_SEED = 0


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work so that stage timings are honest."""
    if device.type == "cuda":
        import torch

        torch.cuda.synchronize(device)


@contextmanager
def seeded(seed: int = RANDOM_SEED):
    """Deterministic random initialisation without touching the caller's global RNG state."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


class Descriptor:
    """Batched, chunked (bounded memory) inference under `torch.inference_mode`.

    `patch_size` is the side in input pixels of one cell of the network's patch grid (`with_patches`).

    Convolutional networks (`channels_last = True`) run channels-last on every device, 1.4x faster on CPU for
    EfficientNet-Lite0. Everything runs in float32 (as the reference) unless `half` is set: then under
    autocast, fp16 on CUDA (with channels-last, the GPU path; written, never run: no GPU here) and bf16 on CPU.
    The result is always float32 on `device`, one L2-normalised row per crop. Subclasses implement `features`.
    """

    channels_last = False
    half = False  # set by `--half`

    def __init__(self, name: str, model: torch.nn.Module, dim: int, weights_sha256: str,
                 device: str | torch.device = "cpu", chunk_size: int = 16, input_size: int = 224,
                 patch_size: int = 14, patch_dim: int | None = None):
        import torch

        self.name = name
        self.dim = dim
        self.patch_size = patch_size
        self.patch_dim = dim if patch_dim is None else patch_dim
        self.weights_sha256 = weights_sha256
        self.input_size = input_size
        self.chunk_size = chunk_size
        self.device = torch.device(device)
        self.model = model.eval().to(self.device)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)

    def features(self, batch: torch.Tensor) -> torch.Tensor:
        """Raw (unnormalised) features of one chunk already on `device`."""
        return self.features_and_patches(batch)[0]

    def features_and_patches(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw features [N, C] and patch descriptors [N, grid * grid, patch_dim] of one chunk, one forward pass."""
        raise NotImplementedError

    @property
    def patch_grid(self) -> int:
        """Patches per side of the input (224 / 14 = 16 for DINOv2, 224 / 32 = 7 for EfficientNet-Lite0)."""
        return self.input_size // self.patch_size

    def _autocast(self):
        import torch

        if not self.half:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=torch.float16 if self.device.type == "cuda" else torch.bfloat16)

    def _chunks(self, batch: torch.Tensor):
        import torch

        expected = (3, self.input_size, self.input_size)
        if batch.ndim != 4 or tuple(batch.shape[1:]) != expected:
            shape = ", ".join(map(str, expected))
            raise CnosError(f"{self.name}: expected crops [N, {shape}], got {list(batch.shape)}")
        for chunk in batch.split(self.chunk_size):
            chunk = chunk.to(self.device, non_blocking=True)
            if self.channels_last:
                chunk = chunk.contiguous(memory_format=torch.channels_last)
            yield chunk

    def __call__(self, batch: torch.Tensor) -> torch.Tensor:
        import torch
        import torch.nn.functional as F

        outputs = []
        with torch.inference_mode(), self._autocast():
            for chunk in self._chunks(batch):
                outputs.append(F.normalize(self.features(chunk).float(), dim=-1))
        return torch.cat(outputs) if outputs else torch.zeros((0, self.dim), device=self.device)

    def with_patches(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """L2-normalised descriptors [N, C] and L2-normalised patch descriptors [N, grid * grid, patch_dim]
        (row-major over the grid), float32 on `device`, from one forward pass per chunk."""
        import torch
        import torch.nn.functional as F

        descriptors, patches = [], []
        with torch.inference_mode(), self._autocast():
            for chunk in self._chunks(batch):
                features, chunk_patches = self.features_and_patches(chunk)
                descriptors.append(F.normalize(features.float(), dim=-1))
                patches.append(F.normalize(chunk_patches.float(), dim=-1))
        if not descriptors:
            cells = self.patch_grid ** 2
            return (torch.zeros((0, self.dim), device=self.device),
                    torch.zeros((0, cells, self.patch_dim), device=self.device))
        return torch.cat(descriptors), torch.cat(patches)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim}, device={str(self.device)!r})"
