"""Descriptor banks: every template of a pack described once, stored with its provenance in one safetensors file.

The metadata records what the descriptors depend on (pack hash, descriptor name and weights sha256, input size,
preprocessing, package version), so `load_bank` can refuse a bank that does not fit the descriptor used at
segment time instead of silently comparing incompatible features.

Version 2 banks also hold what `sam6d` scoring needs (SAM-6D, `Instance_Segmentation_Model/model/detector.py`,
`set_reference_objects` and `set_reference_object_pointcloud`): per-view patch descriptors (fp16) with each
patch's mask coverage, the views' model-to-camera rotations and a point cloud sampled from each model; the
models' sha256 and the sampling join the provenance. A loaded bank keeps its patch descriptors on disk and
reads only the templates asked for (`read_patches`), so a large bank is never loaded whole.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from . import __version__
from .atomic import atomic_path, write_error
from .config import PreprocessConfig
from .descriptors import Descriptor
from .errors import CnosError
from .pack import MANIFEST_NAME, TemplatePack, load_pack
from .preprocess import crop_masks, crop_templates
from .scoring.scores import patch_coverage
from .scoring.templates import MODEL_POINTS, POINT_SEED, sample_model_points
from .weights import sha256_file

BANK_FORMAT = "cnos-descriptor-bank"
BANK_VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1: descriptors only (cnos scoring)
SAM6D_TENSORS = ("patches", "patch_coverage", "rotations", "model_points")


@dataclass
class Bank:
    """Template descriptors [objects, views, C] (float32, L2-normalised), their obj ids and provenance.

    For `sam6d` scoring: rotations [O, V, 3, 3] (model to camera), model_points [O, M, 3] (mm),
    patch_coverage [O, V, P] (share of each patch inside the template mask) and the unit patch descriptors
    [O, V, P, C'] (fp16), in `patches` for a bank built in memory, else read from the file at `path`.
    """

    descriptors: torch.Tensor
    obj_ids: list[int]
    metadata: dict[str, Any]
    rotations: torch.Tensor | None = None
    model_points: torch.Tensor | None = None
    patch_coverage: torch.Tensor | None = None
    patches: torch.Tensor | None = None
    path: Path | None = None

    def check_sam6d(self, source: str = "the bank") -> None:
        """Refuse a bank without the patch descriptors, rotations and point clouds that `sam6d` needs."""
        if self.rotations is None or self.model_points is None or self.patch_coverage is None or (
                self.patches is None and self.path is None):
            raise CnosError(f"{source}: bank (version {self.metadata.get('version')}) has no patch descriptors, "
                            f"view rotations or model points, which --scoring sam6d needs; rebuild it with "
                            f"`cnos bank PACK --descriptor {self.metadata.get('descriptor')} --out BANK` "
                            f"(--scoring cnos still works with it)")

    def read_patches(self, obj_index: torch.Tensor, view_index: torch.Tensor) -> torch.Tensor:
        """Patch descriptors float32 [N, P, C'] of the templates (obj_index[i], view_index[i]); each distinct
        template is read once, from memory or from the file (only its rows)."""
        pairs, inverse = torch.unique(torch.stack([obj_index.cpu(), view_index.cpu()], dim=1), dim=0,
                                      return_inverse=True)
        if self.patches is not None:
            rows = self.patches[pairs[:, 0], pairs[:, 1]]
        else:
            with safe_open(str(self.path), framework="pt", device="cpu") as handle:
                stored = handle.get_slice("patches")
                rows = torch.stack([stored[obj:obj + 1, view:view + 1][0, 0] for obj, view in pairs.tolist()]) \
                    if len(pairs) else torch.zeros((0, *stored.get_shape()[2:]), dtype=torch.float16)
        return rows.float()[inverse]

    @property
    def obj_names(self) -> dict[int, str]:
        """The pack's object names by obj id (banks written before names were kept: none)."""
        return {int(obj_id): name for obj_id, name in self.metadata.get("obj_names", {}).items()}

    @property
    def descriptor_name(self) -> str:
        return self.metadata["descriptor"]

    @property
    def preprocess_config(self) -> PreprocessConfig:
        """The preprocessing the templates went through; proposals must be cropped the same way.
        Banks written before geometries existed were cropped as "exact"."""
        return PreprocessConfig(**{"geometry": "exact", **self.metadata["preprocess"]})

    def check_descriptor(self, expected: str | Descriptor, source: str | None = None) -> None:
        """Refuse a descriptor other than the one that built the bank: a name, or a Descriptor whose weights,
        input size and width must match too. `source` (default: the bank's path) starts the message."""
        source = source or (str(self.path) if self.path is not None else "the bank")
        name = expected if isinstance(expected, str) else expected.name
        rebuild = f"rebuild the bank with `cnos bank PACK --descriptor {name}`"
        if self.metadata.get("descriptor") != name:
            raise CnosError(f"{source}: bank was built with descriptor {self.metadata.get('descriptor')!r}, not "
                            f"{name!r}; their features are not comparable; {rebuild}")
        if isinstance(expected, Descriptor):
            for key, value in (("weights_sha256", expected.weights_sha256), ("input_size", expected.input_size),
                               ("descriptor_dim", expected.dim)):
                if self.metadata.get(key) != value:
                    raise CnosError(f"{source}: bank {key} is {self.metadata.get(key)!r} but the {name} descriptor "
                                    f"has {value!r}; {rebuild} and these weights")


def _object_rows(obj, descriptor: Descriptor, config: PreprocessConfig) -> dict[str, torch.Tensor]:
    """One object's bank rows: descriptors [V, C], patches [V, P, C'] (fp16), patch coverage [V, P] (fp16),
    rotations [V, 3, 3] and model points [M, 3]; the descriptors and patches from one forward pass."""
    masks = obj.load_masks()
    for view, mask in zip(obj.views, masks, strict=True):
        if not mask.any():
            raise CnosError(f"{view.mask_path}: template mask is empty (the object is not in view)")
    descriptors, patches = descriptor.with_patches(crop_templates(obj.load_rgbs(), masks, config))
    return {
        "descriptors": descriptors.float().cpu(),
        "patches": patches.half().cpu(),
        "patch_coverage": patch_coverage(crop_masks(masks, config.size, config.geometry, proposals=False),
                                         descriptor.patch_size).half(),
        "rotations": torch.from_numpy(obj.poses[:, :3, :3]).float(),
        "model_points": torch.from_numpy(sample_model_points(obj.model_path, MODEL_POINTS, POINT_SEED)),
    }


def build_bank(pack: TemplatePack | str | Path, descriptor: Descriptor,
               config: PreprocessConfig = PreprocessConfig(), progress: bool = True) -> Bank:
    """Describe every template of `pack` with `descriptor` (a tqdm bar per object when `progress`)."""
    if not isinstance(pack, TemplatePack):
        pack = load_pack(pack)
    if config.size != descriptor.input_size:
        raise CnosError(f"preprocessing size {config.size} does not match {descriptor.name}'s input "
                        f"size {descriptor.input_size}")
    view_counts = {obj.obj_id: len(obj.views) for obj in pack.objects}
    if len(set(view_counts.values())) > 1:
        raise CnosError(f"{pack.root}: objects have different view counts {view_counts}; a bank needs the same "
                        "number of views per object (re-onboard them with one view count)")
    rows = [_object_rows(obj, descriptor, config)
            for obj in tqdm(pack.objects, desc=f"bank ({descriptor.name})", unit="object", disable=not progress)]
    stacked = {key: torch.stack([row[key] for row in rows]) for key in rows[0]}
    metadata = {
        "format": BANK_FORMAT,
        "version": BANK_VERSION,
        "pack_sha256": pack.content_sha256(),
        "pack_path": str(pack.root.resolve()),
        "descriptor": descriptor.name,
        "weights_sha256": descriptor.weights_sha256,
        "descriptor_dim": descriptor.dim,
        "input_size": descriptor.input_size,
        "preprocess": asdict(config),
        "obj_names": {str(obj.obj_id): obj.name for obj in pack.objects},
        "package_version": __version__,
        "patch_size": descriptor.patch_size,
        "patch_dim": descriptor.patch_dim,
        "model_points": {"count": MODEL_POINTS, "seed": POINT_SEED, "sampler": "trimesh.sample.sample_surface"},
        "models_sha256": {str(obj.obj_id): sha256_file(obj.model_path) for obj in pack.objects},
    }
    return Bank(stacked.pop("descriptors"), pack.obj_ids, metadata, **stacked)


def save_bank(bank: Bank, path: str | Path) -> Path:
    """Write the bank as one safetensors file, atomically (temporary sibling, then rename)."""
    path = Path(path)
    tensors = {"descriptors": bank.descriptors.contiguous().float(),
               "obj_ids": torch.tensor(bank.obj_ids, dtype=torch.int64)}
    if bank.patches is None and bank.path is not None:
        raise CnosError(f"{bank.path}: a loaded bank keeps its patches on disk; copy the file instead of saving it")
    for key in SAM6D_TENSORS:
        if getattr(bank, key) is not None:
            tensors[key] = getattr(bank, key).contiguous()
    metadata = {key: json.dumps(value) for key, value in bank.metadata.items()}
    with atomic_path(path) as temp:
        try:
            save_file(tensors, str(temp), metadata=metadata)
        except Exception as error:  # safetensors reports a failed write as its own error type
            raise write_error(path, *_os_reason(str(error))) from None
    return path


def _os_reason(message: str) -> tuple[str, int | None]:
    """The system's reason and errno in a safetensors error ('... I/O error: File too large (os error 27)')."""
    found = re.search(r"(?:I/O error: )?([^:]*?) \(os error (\d+)\)", message)
    return (found[1], int(found[2])) if found else (message.splitlines()[0], None)


def _read(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], tuple[int, ...] | None]:
    """Every tensor but the patch descriptors (left on disk; their shape is returned), and the metadata."""
    if not path.is_file():
        raise CnosError(f"{path}: bank file not found")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            raw = handle.metadata() or {}
            names = handle.keys()
            tensors = {key: handle.get_tensor(key) for key in names if key != "patches"}
            patches_shape = tuple(handle.get_slice("patches").get_shape()) if "patches" in names else None
    except Exception as error:  # safetensors raises its own error types for corrupt headers
        raise CnosError(f"{path}: not a readable bank file ({str(error).splitlines()[0]})") from None
    if raw.get("format") != json.dumps(BANK_FORMAT):
        raise CnosError(f"{path}: not an opencnos descriptor bank (no '{BANK_FORMAT}' metadata)")
    try:
        return tensors, {key: json.loads(value) for key, value in raw.items()}, patches_shape
    except json.JSONDecodeError as error:
        raise CnosError(f"{path}: bank metadata is corrupt ({error})") from None


def load_bank(path: str | Path, expected_descriptor: str | Descriptor | None = None) -> Bank:
    """Read a bank; with `expected_descriptor` (a name, or a Descriptor to check its weights too) refuse a
    bank built with anything else. Corrupt or foreign files raise CnosError naming them."""
    path = Path(path)
    tensors, metadata, patches_shape = _read(path)
    if metadata.get("version") not in READABLE_VERSIONS:
        raise CnosError(f"{path}: bank version {metadata.get('version')!r} is not supported "
                        f"(this runtime reads versions {', '.join(map(str, READABLE_VERSIONS))}); rebuild the bank")
    descriptors, obj_ids = tensors.get("descriptors"), tensors.get("obj_ids")
    if descriptors is None or obj_ids is None or descriptors.ndim != 3 or len(obj_ids) != len(descriptors):
        raise CnosError(f"{path}: bank tensors are malformed (need descriptors [O, V, C] and O obj_ids)")
    if descriptors.shape[2] != metadata.get("descriptor_dim"):
        raise CnosError(f"{path}: descriptors are {descriptors.shape[2]}-d, metadata says "
                        f"{metadata.get('descriptor_dim')}")
    finite = torch.isfinite(descriptors).all(dim=2)
    if not finite.all():
        bad = sorted({int(obj_ids[o]) for o in torch.nonzero(~finite)[:, 0]})
        raise CnosError(f"{path}: {int((~finite).sum())} descriptors hold NaN or infinite values (objects {bad}); "
                        "rebuild the bank")
    bank = Bank(descriptors, [int(obj_id) for obj_id in obj_ids], metadata, path=path,
                **_sam6d_tensors(path, tensors, patches_shape, metadata, descriptors.shape[:2]))
    if expected_descriptor is not None:
        bank.check_descriptor(expected_descriptor)
    _check_pack_unchanged(bank)
    return bank


def _sam6d_tensors(path: Path, tensors: dict[str, torch.Tensor], patches_shape: tuple[int, ...] | None,
                   metadata: dict[str, Any], objects_views: tuple[int, int]) -> dict[str, torch.Tensor]:
    """The sam6d tensors of a loaded bank (none for a version 1 bank), their shapes checked."""
    present = [key for key in SAM6D_TENSORS if key in tensors or (key == "patches" and patches_shape)]
    if not present:
        return {}
    if len(present) < len(SAM6D_TENSORS):
        raise CnosError(f"{path}: bank has {', '.join(present)} but lacks "
                        f"{', '.join(sorted(set(SAM6D_TENSORS) - set(present)))}; rebuild the bank")
    objects, views = objects_views
    cells = (metadata.get("input_size", 0) // max(1, metadata.get("patch_size", 1))) ** 2
    expected = {"patches": (objects, views, cells, metadata.get("patch_dim")),
                "patch_coverage": (objects, views, cells), "rotations": (objects, views, 3, 3),
                "model_points": (objects, metadata.get("model_points", {}).get("count"), 3)}
    shapes = {key: tuple(tensors[key].shape) for key in SAM6D_TENSORS if key != "patches"}
    shapes["patches"] = tuple(patches_shape)
    for key, shape in expected.items():
        if shapes[key] != shape:
            raise CnosError(f"{path}: bank tensor {key} is {list(shapes[key])}, expected {list(shape)}")
    return {key: tensors[key] for key in SAM6D_TENSORS if key != "patches"}


def _check_pack_unchanged(bank: Bank) -> None:
    """Refuse a bank whose recorded pack still exists but no longer has the content the bank describes."""
    pack_path = Path(bank.metadata.get("pack_path") or "")
    if not bank.metadata.get("pack_path") or not (pack_path / MANIFEST_NAME).is_file():
        return
    if load_pack(pack_path).content_sha256() != bank.metadata.get("pack_sha256"):
        raise CnosError(f"{bank.path}: bank is stale, its pack {pack_path} changed after it was built; rebuild it "
                        f"with: cnos bank {pack_path} --descriptor {bank.descriptor_name} --out {bank.path}")
