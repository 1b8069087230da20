"""Descriptors: real DINOv2 (timm) and EfficientNet-Lite0 architectures, official-format checkpoints written
here, clear errors for wrong ones, no network."""

import functools
import urllib.error

import numpy as np
import pytest
import skimage.data
import torch
import torch.nn.functional as F

from cnos_runtime import weights
from cnos_runtime.descriptors import DESCRIPTORS, RANDOM_WEIGHTS, build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.preprocess import crop_proposals


@pytest.fixture(autouse=True)
def no_network(tmp_path, monkeypatch):
    monkeypatch.setenv("CNOS_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("CNOS_OFFLINE", raising=False)

    def offline(url, out, progress):
        raise urllib.error.URLError("no network in tests")

    monkeypatch.setattr(weights, "_fetch", offline)


def meta_checkpoint(timm_name, dim, seed=1, **overrides):
    """A state dict with Meta's key names, as `dinov2_*_pretrain.pth` holds them: 518 px (37x37 pos_embed),
    a `mask_token`, and for ViT-G the fused SwiGLU `mlp.w12` / `mlp.w3`. A new dict each call (tests edit
    it); its tensors are made once per arguments and must not be changed in place."""
    return dict(_meta_state(timm_name, dim, seed, tuple(sorted(overrides.items()))))


@functools.cache
def _meta_state(timm_name, dim, seed, overrides):
    import timm  # here, not at the top: a worker that runs no DINOv2 test never imports it (3 CPU-s)

    torch.manual_seed(seed)
    source = timm.create_model(timm_name, pretrained=False, img_size=518, num_classes=0, **dict(overrides))
    state = {}
    for key, value in source.state_dict().items():
        key = key.replace("mlp.fc1", "mlp.w12").replace("mlp.fc2", "mlp.w3") if "giant" in timm_name else key
        state[key] = value.clone()
    state["mask_token"] = torch.zeros(1, dim)
    return state


def random_crops(count, seed=0):
    return torch.randn(count, 3, 224, 224, generator=torch.Generator().manual_seed(seed))


def test_registry_names():
    assert set(DESCRIPTORS) == {"dinov2_vits14", "dinov2_vitb14", "dinov2_vitl14", "dinov2_vitg14",
                                "efficientnet_lite0"}
    with pytest.raises(CnosError, match="unknown descriptor 'clip'"):
        build_descriptor("clip")


def test_vits14_random_weights_give_normalised_rows():
    descriptor = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, chunk_size=2, depth=2)
    assert descriptor.dim == 384 and descriptor.input_size == 224
    crops = random_crops(5)
    features = descriptor(crops)
    assert features.shape == (5, 384) and features.dtype == torch.float32
    torch.testing.assert_close(features.norm(dim=1), torch.ones(5))
    # Chunking and batch composition do not change a crop's descriptor.
    torch.testing.assert_close(descriptor(crops[3:4])[0], features[3], atol=1e-5, rtol=1e-4)
    assert descriptor(crops[:0]).shape == (0, 384)
    # Different crops give different descriptors (the network is not constant).
    assert (features[0] @ features[1]).item() < 0.99


def test_output_is_the_final_norm_of_the_cls_token():
    descriptor = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=3)
    model = descriptor.model
    crops = random_crops(2, seed=3)
    with torch.inference_mode():
        tokens = model.patch_embed(crops)
        tokens = torch.cat([model.cls_token.expand(2, -1, -1), tokens], dim=1) + model.pos_embed
        for block in model.blocks:
            tokens = block(tokens)
        expected = F.normalize(model.norm(tokens)[:, 0], dim=-1)
    torch.testing.assert_close(descriptor(crops), expected, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name, dim", [("dinov2_vitb14", 768), ("dinov2_vitl14", 1024), ("dinov2_vitg14", 1536)])
def test_larger_variants_have_their_width(name, dim):
    descriptor = build_descriptor(name, weights=RANDOM_WEIGHTS, depth=1)  # full width, one block
    assert descriptor.dim == dim
    assert descriptor(random_crops(1)).shape == (1, dim)


def test_loads_official_meta_checkpoint(tmp_path):
    state = meta_checkpoint("vit_small_patch14_dinov2", 384)
    assert state["pos_embed"].shape == (1, 1 + 37 * 37, 384) and "blocks.0.ls1.gamma" in state
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)
    descriptor = build_descriptor("dinov2_vits14", weights=path)
    loaded = descriptor.model.state_dict()
    for key in ("cls_token", "patch_embed.proj.weight", "blocks.0.ls1.gamma", "blocks.11.mlp.fc2.weight", "norm.bias"):
        torch.testing.assert_close(loaded[key], state[key])
    # pos_embed: the cls entry is kept, the 37x37 grid is resampled to 16x16 for 224 px input the way DINOv2's
    # interpolate_pos_encoding does it at run time: bicubic with scale factor (224 / 14 + 0.1) / 37.
    assert loaded["pos_embed"].shape == (1, 1 + 16 * 16, 384)
    torch.testing.assert_close(loaded["pos_embed"][:, 0], state["pos_embed"][:, 0])
    grid = state["pos_embed"][0, 1:].reshape(1, 37, 37, 384).permute(0, 3, 1, 2)
    resampled = F.interpolate(grid, scale_factor=16.1 / 37, mode="bicubic")
    torch.testing.assert_close(loaded["pos_embed"][0, 1:], resampled.permute(0, 2, 3, 1).reshape(256, 384))
    plain = F.interpolate(grid, size=(16, 16), mode="bicubic").permute(0, 2, 3, 1).reshape(256, 384)
    assert not torch.allclose(loaded["pos_embed"][0, 1:], plain, atol=1e-4)  # the offset matters
    assert descriptor.weights_sha256 == weights.sha256_file(path)
    random = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS)
    assert not torch.allclose(descriptor(random_crops(1)), random(random_crops(1)))


@pytest.mark.slow  # a ViT-g block at 518 px; the ViT-S checkpoint tests are fast
def test_loads_meta_vitg14_swiglu_names(tmp_path):
    state = meta_checkpoint("vit_giant_patch14_dinov2", 1536, depth=1)
    assert "blocks.0.mlp.w12.weight" in state and "blocks.0.mlp.fc1.weight" not in state
    path = tmp_path / "dinov2_vitg14_pretrain.pth"
    torch.save(state, path)
    descriptor = build_descriptor("dinov2_vitg14", weights=path, depth=1)
    loaded = descriptor.model.state_dict()
    torch.testing.assert_close(loaded["blocks.0.mlp.fc1.weight"], state["blocks.0.mlp.w12.weight"])
    torch.testing.assert_close(loaded["blocks.0.mlp.fc2.weight"], state["blocks.0.mlp.w3.weight"])


def test_loads_timm_safetensors_checkpoint(tmp_path):
    from safetensors.torch import save_file

    state = meta_checkpoint("vit_small_patch14_dinov2", 384, seed=2)
    del state["mask_token"]  # timm's own DINOv2 checkpoints have none
    save_file(state, tmp_path / "model.safetensors")
    descriptor = build_descriptor("dinov2_vits14", weights=tmp_path / "model.safetensors")
    loaded = descriptor.model.state_dict()
    torch.testing.assert_close(loaded["blocks.3.attn.qkv.weight"], state["blocks.3.attn.qkv.weight"])


def test_wrong_keys_are_listed(tmp_path):
    state = meta_checkpoint("vit_small_patch14_dinov2", 384)
    state["blocks.0.attention.qkv.weight"] = state.pop("blocks.0.attn.qkv.weight")
    del state["norm.weight"]
    torch.save(state, tmp_path / "renamed.pth")
    with pytest.raises(CnosError) as error:
        build_descriptor("dinov2_vits14", weights=tmp_path / "renamed.pth")
    message = str(error.value)
    assert "renamed.pth: checkpoint does not fit dinov2_vits14" in message
    assert "missing keys blocks.0.attn.qkv.weight, norm.weight (2)" in message
    assert "unexpected keys blocks.0.attention.qkv.weight (1)" in message


def test_checkpoint_of_another_size_is_refused(tmp_path):
    torch.save(meta_checkpoint("vit_small_patch14_dinov2", 384), tmp_path / "small.pth")
    with pytest.raises(CnosError, match=r"small\.pth: checkpoint does not fit dinov2_vitb14"):
        build_descriptor("dinov2_vitb14", weights=tmp_path / "small.pth", depth=1)


def test_weights_from_cache_and_offline_error(tmp_path):
    with pytest.raises(CnosError) as error:
        build_descriptor("dinov2_vits14")
    assert "dinov2_vits14_pretrain.pth" in str(error.value)
    assert "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth" in str(error.value)
    cached = tmp_path / "cache" / "dinov2_vits14_pretrain.pth"
    cached.parent.mkdir(parents=True, exist_ok=True)
    torch.save(meta_checkpoint("vit_small_patch14_dinov2", 384), cached)
    assert build_descriptor("dinov2_vits14").weights_sha256 == weights.sha256_file(cached)


def test_pickle_with_code_is_not_run(tmp_path):
    marker = tmp_path / "ran.txt"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"cls_token": torch.zeros(1), "evil": Payload()}, tmp_path / "evil.pth")
    with pytest.raises(CnosError, match=r"evil\.pth: not a loadable tensor checkpoint"):
        build_descriptor("dinov2_vits14", weights=tmp_path / "evil.pth")
    assert not marker.exists()


def test_bad_batch_shape():
    descriptor = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=1)
    with pytest.raises(CnosError, match=r"expected crops \[N, 3, 224, 224\], got \[2, 3, 64, 64\]"):
        descriptor(torch.zeros(2, 3, 64, 64))


def test_efficientnet_lite0_shipped_weights_see_a_cat():
    descriptor = build_descriptor("efficientnet_lite0")
    assert descriptor.dim == 1280
    image = skimage.data.chelsea()
    whole = np.ones(image.shape[:2], bool)[None]
    crops = crop_proposals(image, whole)
    logits = descriptor.logits(crops)
    assert logits.shape == (1, 1000)
    assert 281 <= int(logits.argmax()) <= 285  # ImageNet cat classes (tabby, tiger cat, Persian, Siamese, Egyptian)
    features = descriptor(crops)
    assert features.shape == (1, 1280)
    torch.testing.assert_close(features.norm(dim=1), torch.ones(1))


def test_efficientnet_lite0_wrong_checkpoint(tmp_path):
    torch.save({"_conv_stem.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(CnosError, match=r"bad\.pth: checkpoint does not fit efficientnet_lite0"):
        build_descriptor("efficientnet_lite0", weights=tmp_path / "bad.pth")


def test_batches_are_chunked_under_inference_mode():
    descriptor = build_descriptor("efficientnet_lite0", chunk_size=2)
    seen = []
    original = descriptor.features

    def recording(batch):
        seen.append((len(batch), torch.is_inference_mode_enabled()))
        return original(batch)

    descriptor.features = recording
    features = descriptor(random_crops(5))
    assert seen == [(2, True), (2, True), (1, True)]
    assert not features.requires_grad


def test_half_runs_under_bf16_autocast_on_cpu_and_stays_close():
    descriptor = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=2)
    crops = random_crops(3)
    full = descriptor(crops)
    assert torch.equal(full, descriptor(crops))  # float32 by default: deterministic, no autocast
    descriptor.half = True
    half = descriptor(crops)
    assert half.dtype == torch.float32 and not torch.equal(half, full)
    assert (half * full).sum(dim=1).min() > 0.99
