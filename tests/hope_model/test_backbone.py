"""Frozen DINOv3 through the real loading path (a tiny random model saved with save_pretrained)."""
import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hope_data.errors import HopeError
from hope_data.store import StoreWriter, Track, open_store
from hope_model.backbone import FrozenBackbone, app, extract_features
from hope_model.data import StoreClips

REGISTERS = 4


@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                          num_register_tokens=REGISTERS, image_size=224, patch_size=16)
    path = tmp_path_factory.mktemp("dinov3")
    DINOv3ViTModel(cfg).eval().save_pretrained(path)
    return path


def _images(n, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 224, 224, 3), dtype=np.uint8)


def test_patch_tokens_drop_class_and_register_tokens(tiny_dinov3):
    from transformers import DINOv3ViTModel

    backbone = FrozenBackbone(tiny_dinov3)
    assert (backbone.num_prefix_tokens, backbone.num_patches, backbone.hidden_size) == (1 + REGISTERS, 196, 32)
    images = _images(2)
    tokens = backbone.patch_tokens(torch.from_numpy(images))
    assert tokens.shape == (2, 196, 32)
    # Independent path: ImageNet normalisation by hand, the model's raw output, slice [1 + R:].
    x = (images / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    reference = DINOv3ViTModel.from_pretrained(tiny_dinov3).eval()
    with torch.no_grad():
        hidden = reference(pixel_values=torch.from_numpy(x.transpose(0, 3, 1, 2)).float()).last_hidden_state
    assert hidden.shape[1] == 1 + REGISTERS + 196
    torch.testing.assert_close(tokens, hidden[:, 1 + REGISTERS :], rtol=1e-4, atol=1e-5)
    assert not any(p.requires_grad for p in backbone.parameters())
    # the safetensors file itself is accepted too
    assert FrozenBackbone(tiny_dinov3 / "model.safetensors").num_patches == 196


def test_missing_or_foreign_weights_name_the_path(tmp_path):
    with pytest.raises(HopeError, match="nowhere: backbone weights not found"):
        FrozenBackbone(tmp_path / "nowhere")
    meta = tmp_path / "dinov3_vitb16_pretrain_lvd1689m-73cec8be.pth"
    meta.write_bytes(b"x")
    with pytest.raises(HopeError, match="Meta-format checkpoint"):
        FrozenBackbone(meta)
    with pytest.raises(HopeError, match="config.json: missing"):
        FrozenBackbone(tmp_path)


def _image_store(path, n=12):
    frames = Track.empty_labels(n)
    frames["source_frame"] = np.arange(n, dtype=np.int64)
    jpegs = [cv2.imencode(".jpg", img)[1].tobytes() for img in _images(n, seed=3)[:, :, :, ::-1]]
    attrs = {"source": "img", "source_release": "test", "pressure_unit": "kPa",
             "contact_rule": {"kind": "force", "threshold": 1.0, "unit": "kPa"}, "mano_origin": "none",
             "image_mode": "full", "licence": {"name": "test", "redistribution": "allowed"},
             "converter": {"name": "test", "version": "0"}}
    writer = StoreWriter(path, attrs)
    writer.add_track(Track("t0", "train", "right", "c", "s", frames, jpegs))
    writer.mark_unit_done("all", 1)
    writer.publish()
    return jpegs


def test_extract_caches_float16_tokens_in_the_store(tiny_dinov3, tmp_path):
    from hope_model.data import decode_frames

    jpegs = _image_store(tmp_path / "store")
    result = CliRunner().invoke(app, ["extract", str(tmp_path / "store"), "--weights", str(tiny_dinov3), "--batch-size", "5"])
    assert result.exit_code == 0, result.output
    store = open_store(tmp_path / "store")  # still a complete, readable store
    cached = store.group["features/dinov3-vitb16/patch_tokens"]
    assert cached.shape == (12, 196, 32) and cached.dtype == np.float16
    expected = FrozenBackbone(tiny_dinov3).patch_tokens(torch.from_numpy(decode_frames(jpegs)))
    np.testing.assert_allclose(cached[:].astype(np.float32), expected.numpy(), rtol=2e-3, atol=2e-3)
    assert store.manifest["features"]["dinov3-vitb16"]["num_register_tokens"] == REGISTERS
    clips = StoreClips(tmp_path / "store", clip_len=4, stride=4, use_rgb=True)
    np.testing.assert_array_equal(clips[1]["patch_tokens"], cached[4:8])
    again = CliRunner().invoke(app, ["extract", str(tmp_path / "store"), "--weights", str(tiny_dinov3)])
    assert again.exit_code == 1 and "exists already" in again.output
    with pytest.raises(HopeError, match="no cached 'features/dinov3-vitb16-other/patch_tokens'"):
        StoreClips(tmp_path / "store", use_rgb=True, backbone_id="dinov3-vitb16-other")
