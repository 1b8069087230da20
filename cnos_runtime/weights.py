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
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from .atomic import atomic_path
from .errors import CnosError

_DINOV2 = "https://dl.fbaipublicfiles.com/dinov2"
_SAM = "https://dl.fbaipublicfiles.com/segment_anything"
_SAM2 = "https://dl.fbaipublicfiles.com/segment_anything_2/092824"
_ULTRALYTICS = "https://github.com/ultralytics/assets/releases/download/v8.2.0"


@dataclass(frozen=True)
class Checkpoint:
    """A downloadable checkpoint and the sha256 of the published file."""

    filename: str
    url: str
    sha256: str


def _dinov2(variant: str, sha256: str) -> Checkpoint:
    filename = f"dinov2_{variant}_pretrain.pth"
    return Checkpoint(filename, f"{_DINOV2}/dinov2_{variant}/{filename}", sha256)


# Meta and Ultralytics publish no checksums; these digests of the official files agree across many
# independent projects that pin them (e.g. refiners' DINOv2 conversion scripts, micro-sam's SAM registry).
CHECKPOINTS = {
    "dinov2_vits14": _dinov2("vits14", "b938bf1bc15cd2ec0feacfe3a1bb553fe8ea9ca46a7e1d8d00217f29aef60cd9"),
    "dinov2_vitb14": _dinov2("vitb14", "0b8b82f85de91b424aded121c7e1dcc2b7bc6d0adeea651bf73a13307fad8c73"),
    "dinov2_vitl14": _dinov2("vitl14", "d5383ea8f4877b2472eb973e0fd72d557c7da5d3611bd527ceeb1d7162cbf428"),
    "dinov2_vitg14": _dinov2("vitg14", "baf8467e50af277596bbbafa06887c177ee899ab46033649c383577d7e9309d3"),
    "sam_vit_h": Checkpoint("sam_vit_h_4b8939.pth", f"{_SAM}/sam_vit_h_4b8939.pth",
                            "a7bf3b02f3ebf1267aba913ff637d9a2d5c33d3173bb679e46d9f338c26f262e"),
    "sam_vit_l": Checkpoint("sam_vit_l_0b3195.pth", f"{_SAM}/sam_vit_l_0b3195.pth",
                            "3adcc4315b642a4d2101128f611684e8734c41232a17c648ed1693702a49a622"),
    "sam_vit_b": Checkpoint("sam_vit_b_01ec64.pth", f"{_SAM}/sam_vit_b_01ec64.pth",
                            "ec2df62732614e57411cdcf32a23ffdf28910380d03139ee0f4fcbe91eb8c912"),
    # SAM 2.1 (facebookresearch/sam2 checkpoints/download_ckpts.sh); digests = Hugging Face's LFS sha256 of
    # facebook/sam2.1-hiera-* (the same files), as pinned by independent projects.
    "sam2_hiera_t": Checkpoint("sam2.1_hiera_tiny.pt", f"{_SAM2}/sam2.1_hiera_tiny.pt",
                               "7402e0d864fa82708a20fbd15bc84245c2f26dff0eb43a4b5b93452deb34be69"),
    "sam2_hiera_s": Checkpoint("sam2.1_hiera_small.pt", f"{_SAM2}/sam2.1_hiera_small.pt",
                               "6d1aa6f30de5c92224f8172114de081d104bbd23dd9dc5c58996f0cad5dc4d38"),
    "sam2_hiera_b+": Checkpoint("sam2.1_hiera_base_plus.pt", f"{_SAM2}/sam2.1_hiera_base_plus.pt",
                                "a2345aede8715ab1d5d31b4a509fb160c5a4af1970f199d9054ccfb746c004c5"),
    "sam2_hiera_l": Checkpoint("sam2.1_hiera_large.pt", f"{_SAM2}/sam2.1_hiera_large.pt",
                               "2647878d5dfa5098f2f8649825738a9345572bae2d4350a2468587ece47dd318"),
    "fastsam_x": Checkpoint("FastSAM-x.pt", f"{_ULTRALYTICS}/FastSAM-x.pt",
                            "752cadc2828edb1cd4bc4f9eb587100631af06ea2108f4c9ed56df4755701e76"),
    "fastsam_s": Checkpoint("FastSAM-s.pt", f"{_ULTRALYTICS}/FastSAM-s.pt",
                            "c9f78716a81c7aff0d608ccc73e1b82ab3aaad86005049f6a92106a0be6d0844"),
}

# The checkpoints that are pickles with code (ultralytics unpickles them): loaded only when their sha256 is one
# of these official releases. The FastSAM digests are GitHub's own `digest` of the ultralytics/assets release
# files (v8.2.0 and v8.4.0 hold the same bytes: 144,972,346 and 23,851,578).
PINNED_PICKLES = {CHECKPOINTS[name].sha256: CHECKPOINTS[name].filename for name in ("fastsam_x", "fastsam_s")}


# Weights that ship inside the package (nothing to download): file name -> sha256, checked on every load.
# cnos_runtime/proposals/weights/ holds them, with a JSON of how each was made beside it.
SHIPPED = {
    "proposer_lite0.safetensors": "8d51f10e4c806d0a953ea9ea0587320028cc3573b66ca40158f44b85572182aa",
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
    """Download into a temporary sibling, check the sha256, then rename into place; Ctrl+C leaves nothing."""
    try:
        with atomic_path(destination, suffix=".part") as temp:
            with temp.open("wb") as out:
                _fetch(checkpoint.url, out, progress)
            digest = sha256_file(temp)
            if digest != checkpoint.sha256:
                raise CnosError(f"{checkpoint.url}: downloaded file has sha256 {digest}, expected {checkpoint.sha256}; "
                                "the download is corrupt or the file changed upstream")
    except (urllib.error.URLError, OSError) as error:
        raise CnosError(
            f"{destination}: checkpoint not found and the download from {checkpoint.url} failed ({error}); "
            f"download it there yourself or pass its path"
        ) from None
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
