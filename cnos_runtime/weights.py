"""Model checkpoints: official URLs, the cache folder, verified downloads and safe loading.

The cache is `$CNOS_HOME` or, by default, `$XDG_CACHE_HOME/opencnos` (`~/.cache/opencnos`). A checkpoint is
taken from an explicit path, else from the cache, else downloaded into the cache (unless `CNOS_OFFLINE=1`)
with a progress bar and a sha256 check. Checkpoints are never unpickled with code execution: safetensors, or
`torch.load(weights_only=True)`; the one exception, FastSAM's `.pt` (ultralytics unpickles it), is loaded only
when its sha256 is an official release's or the user trusts the file explicitly (`check_pinned_pickle`).
"""

from __future__ import annotations

import hashlib
import os
import urllib.error
import urllib.request
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

from .atomic import atomic_path
from .descriptors import DESCRIPTORS
from .errors import CnosError
from .proposals import PROPOSERS
from .stages import Checkpoint

if TYPE_CHECKING:
    import torch

# name -> Checkpoint: the checkpoints every proposer and descriptor declares in its spec (`cnos_runtime.stages`).
CHECKPOINTS: dict[str, Checkpoint] = {
    name: checkpoint for registry in (PROPOSERS, DESCRIPTORS) for spec in registry.values()
    for name, checkpoint in spec.checkpoints.items()
}

# The checkpoints that are pickles with code (ultralytics unpickles them): loaded only when their sha256 is one
# of these official releases.
PINNED_PICKLES = {checkpoint.sha256: checkpoint.filename for checkpoint in CHECKPOINTS.values() if checkpoint.pickled}


# Weights that ship inside the package (nothing to download): file name -> sha256, checked on every load.
# cnos_runtime/proposals/weights/ holds them, with a JSON of how each was made beside it.
SHIPPED = {
    "proposer_lite0.safetensors": "8d51f10e4c806d0a953ea9ea0587320028cc3573b66ca40158f44b85572182aa",
    "proposer_objectness.safetensors": "60c31684bc73e0e8792458b5ca8db5fd8790f68f7ae98ca8a738ed567334f491",
}


def cache_dir() -> Path:
    """Where checkpoints are cached: $CNOS_HOME, else the user cache folder."""
    if os.environ.get("CNOS_HOME"):
        return Path(os.environ["CNOS_HOME"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser() / "opencnos"


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(chunk_bytes), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _fetch(url: str, out, progress: bool) -> None:
    """Stream `url` into the binary file `out` with a tqdm bar (the only function that touches the network)."""
    with urllib.request.urlopen(url, timeout=60) as response:
        total = int(response.headers.get("Content-Length") or 0) or None
        with tqdm(total=total, unit="B", unit_scale=True, desc=Path(url).name, disable=not progress) as bar:
            for chunk in iter(lambda: response.read(1 << 20), b""):
                out.write(chunk)
                bar.update(len(chunk))


def download(checkpoint: Checkpoint, destination: Path, progress: bool = True) -> Path:
    """Download into a temporary sibling, check the sha256, then rename into place; Ctrl+C leaves nothing. A
    network failure names the URL; a failed write (a full disk) names `destination` (`atomic_path`)."""
    with atomic_path(destination, suffix=".part") as temp:
        with temp.open("wb") as out:
            try:
                _fetch(checkpoint.url, out, progress)
            except (urllib.error.URLError, ConnectionError, TimeoutError) as error:
                raise CnosError(
                    f"{destination}: checkpoint not found and the download from {checkpoint.url} failed ({error}); "
                    f"download it there yourself or pass its path"
                ) from None
        digest = sha256_file(temp)
        if digest != checkpoint.sha256:
            raise CnosError(f"{checkpoint.url}: downloaded file has sha256 {digest}, expected {checkpoint.sha256}; "
                            "the download is corrupt or the file changed upstream")
    return destination


def resolve_checkpoint(name: str, path: str | Path | None = None, progress: bool = True) -> Path:
    """The checkpoint file for `name`: `path` if given, else the cached file, else a fresh download."""
    if path is not None:
        path = Path(path).expanduser()
        if not path.is_file():
            raise CnosError(f"{path}: checkpoint file not found")
        return path
    if name not in CHECKPOINTS:
        raise CnosError(f"no known checkpoint named {name!r}; known: {', '.join(CHECKPOINTS)}")
    checkpoint = CHECKPOINTS[name]
    cached = cache_dir() / checkpoint.filename
    if cached.is_file():
        return cached
    if os.environ.get("CNOS_OFFLINE") == "1":
        raise CnosError(f"{cached}: checkpoint not found and CNOS_OFFLINE=1; download {checkpoint.url} "
                        f"to that path or pass its path")
    return download(checkpoint, cached, progress)


def check_pinned_pickle(path: str | Path, trust: bool = False) -> Path:
    """`path` if its sha256 is an official release in PINNED_PICKLES or `trust` is set, else a CnosError: a
    pickle runs code when it is loaded, so an unknown one is never handed to a library that unpickles it."""
    path = Path(path)
    if trust:
        return path
    digest = sha256_file(path)
    if digest not in PINNED_PICKLES:
        raise CnosError(f"{path}: sha256 {digest} is not an official release ({', '.join(PINNED_PICKLES.values())}); "
                        "loading it unpickles code, so pass --trust-checkpoint only if you trust this file")
    return path


def load_state_dict_safely(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors from a .safetensors file or a plain torch checkpoint, never running pickled code."""
    import torch

    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path), device="cpu")
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CnosError(f"{path}: checkpoint file not found") from None
    except Exception as error:  # weights_only refuses code; also truncated files, wrong formats
        raise CnosError(
            f"{path}: not a loadable tensor checkpoint (refused to unpickle anything but tensors): "
            f"{str(error).splitlines()[0]}"
        ) from None
    if not isinstance(state, dict):
        raise CnosError(f"{path}: checkpoint holds a {type(state).__name__}, expected a dict of tensors")
    return state
