"""VertexFormer: the input ablations, the gated pressure head, attention against explicit formulas."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hope_model.config import ModelConfig
from hope_model.losses import hope_loss
from hope_model.model import CrossAttention, SelfAttention, VertexFormer, rotation_6d

B, T, P, C = 2, 3, 5, 12


def tiny(**flags) -> ModelConfig:
    return ModelConfig(dim=16, layers=2, heads=2, patch_dim=C, max_frames=8, **flags)


def batch(seed=0, t=T):
    g = torch.Generator().manual_seed(seed)
    return {
        "verts_local": torch.randn(B, t, 778, 3, generator=g) * 0.05,
        "global_orient": torch.randn(B, t, 3, generator=g),
        "transl": torch.randn(B, t, 3, generator=g) * 0.3,
        "patch_tokens": torch.randn(B, t, P, C, generator=g),
    }


def test_rotation_6d_matches_scipy():
    aa = np.random.default_rng(0).normal(size=(7, 3))
    aa[0] = 0
    m = Rotation.from_rotvec(aa).as_matrix()
    expected = np.concatenate([m[:, :, 0], m[:, :, 1]], axis=1)
    got = rotation_6d(torch.from_numpy(aa)).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_attention_equals_explicit_softmax():
    torch.manual_seed(0)
    attn, cross = SelfAttention(8, 2), CrossAttention(8, 2)
    x, mem = torch.randn(3, 6, 8), torch.randn(3, 4, 8)

    def explicit(q, k, v, proj):  # per head: softmax(q k^T / sqrt(dh)) v, heads concatenated
        heads = []
        for h in range(2):
            qh, kh, vh = (m[..., 4 * h : 4 * h + 4] for m in (q, k, v))
            heads.append(torch.softmax(qh @ kh.transpose(1, 2) / 2.0, -1) @ vh)
        return proj(torch.cat(heads, -1))

    q, k, v = attn.qkv(x).split(8, -1)
    torch.testing.assert_close(attn(x), explicit(q, k, v, attn.proj))
    k2, v2 = cross.kv(mem).split(8, -1)
    torch.testing.assert_close(cross(x, mem), explicit(cross.q(x), k2, v2, cross.proj))


def test_pressure_is_gate_times_force_and_exactly_zero_without_contact():
    torch.manual_seed(0)
    model = VertexFormer(tiny())
    out = model(batch())
    torch.testing.assert_close(out["pressure"], torch.sigmoid(out["contact_logit"]) * out["force"])
    assert (out["force"] >= 0).all()
    with torch.no_grad():
        model.contact_head.weight.zero_()
        model.contact_head.bias.fill_(-1e4)  # contact probability exactly 0 in float32
    out = model(batch())
    assert (torch.sigmoid(out["contact_logit"]) == 0).all() and (out["force"] > 0).all()
    assert (out["pressure"] == 0).all()


def test_gate_shift_of_ln_w_undoes_a_pos_weighted_logit():
    """A logit raised by ln 5 (what BCE pos_weight 5 does to it) gates pressure as the unweighted logit would."""
    torch.manual_seed(0)
    plain = VertexFormer(tiny())
    shifted = VertexFormer(tiny(pressure_gate_shift=math.log(5.0)))
    shifted.load_state_dict(plain.state_dict())
    with torch.no_grad():
        shifted.contact_head.bias += math.log(5.0)
    a, b = plain(batch()), shifted(batch())
    torch.testing.assert_close(b["pressure"], a["pressure"], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(b["contact_logit"], a["contact_logit"] + math.log(5.0))


def test_without_rgb_output_ignores_patch_tokens():
    torch.manual_seed(0)
    model = VertexFormer(tiny(use_rgb=False))
    assert not any("cross" in n or "patch" in n for n, _ in model.named_parameters())
    a, b = batch(0), batch(0)
    b["patch_tokens"] = torch.randn_like(b["patch_tokens"]) * 100
    torch.testing.assert_close(model(a)["pressure"], model(b)["pressure"], rtol=0, atol=0)
    del b["patch_tokens"]
    torch.testing.assert_close(model(a)["pressure"], model(b)["pressure"], rtol=0, atol=0)
    with_rgb = VertexFormer(tiny())
    b = batch(0)
    b["patch_tokens"] = torch.randn_like(b["patch_tokens"])
    assert not torch.allclose(with_rgb(a)["pressure"], with_rgb(b)["pressure"])


@pytest.mark.parametrize("use_temporal", [False, True])
def test_temporal_flag_controls_cross_frame_dependence(use_temporal):
    torch.manual_seed(0)
    model = VertexFormer(tiny(use_temporal=use_temporal))
    a, b = batch(0), batch(0)
    for key in a:  # change every input of frames 0 and 2, keep frame 1
        b[key][:, [0, 2]] = torch.randn_like(b[key][:, [0, 2]])
    out_a, out_b = model(a), model(b)
    same = torch.equal(out_a["contact_logit"][:, 1], out_b["contact_logit"][:, 1])
    assert same == (not use_temporal)
    if not use_temporal:  # and the frame alone gives the same answer as inside the clip
        single = {k: v[:, 1:2] for k, v in a.items()}
        torch.testing.assert_close(model(single)["pressure"][:, 0], out_a["pressure"][:, 1])


def test_without_pose_posed_vertices_are_ignored_but_global_transform_is_not():
    torch.manual_seed(0)
    model = VertexFormer(tiny(use_pose=False))
    model.set_canonical_vertices(torch.randn(778, 3) * 0.05)
    a, b = batch(0), batch(0)
    b["verts_local"] = torch.randn_like(b["verts_local"])
    torch.testing.assert_close(model(a)["pressure"], model(b)["pressure"], rtol=0, atol=0)
    b["transl"] = b["transl"] + 0.1
    assert not torch.allclose(model(a)["pressure"], model(b)["pressure"])


def test_mha_reference_is_the_same_network():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_model.py"
    spec = importlib.util.spec_from_file_location("bench_model", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    torch.manual_seed(0)
    cfg = tiny()
    ours, ref = VertexFormer(cfg), bench.VertexFormerMHA(cfg)
    bench.copy_weights(ours, ref)
    x = batch(1)
    torch.testing.assert_close(ours(x)["pressure"], ref(x)["pressure"], rtol=1e-5, atol=1e-6)


def test_loss_masks_and_values():
    logit = torch.tensor([[[0.0, 2.0, -1.0]]])
    out = {"contact_logit": logit, "pressure": torch.tensor([[[1.0, 3.0, 0.0]]])}
    lab = {
        "contact": torch.tensor([[[True, False, True]]]),
        "contact_valid": torch.tensor([[[True, True, False]]]),
        "pressure": torch.tensor([[[2.0, 0.0, 9.0]]]),
        "pressure_valid": torch.tensor([[[True, False, False]]]),
    }
    loss = hope_loss(out, lab, lambda_c=2.0, lambda_p=0.5)
    bce = (math.log(2) + (2.0 + math.log1p(math.exp(-2.0)))) / 2  # -log sigmoid(0), -log(1 - sigmoid(2))
    assert loss["loss_contact"].item() == pytest.approx(bce)
    assert loss["loss_pressure"].item() == pytest.approx(1.0)
    assert loss["loss"].item() == pytest.approx(2 * bce + 0.5)
    lab["pressure_valid"][:] = False  # a contact-only sample: no pressure term, no NaN
    assert hope_loss(out, lab)["loss_pressure"].item() == 0.0


def test_overfits_small_batch():
    """Tiny model, one fixed batch of hands near a plane: contact below 10 mm, pressure = k x depth."""
    torch.manual_seed(0)
    cfg = ModelConfig(dim=32, layers=1, heads=2, use_rgb=False, max_frames=4)
    model = VertexFormer(cfg)
    g = torch.Generator().manual_seed(3)
    verts = torch.randn(2, 2, 778, 3, generator=g) * 0.04
    transl = torch.tensor([0.0, 0.0, 0.005]).expand(2, 2, 3) + torch.randn(2, 2, 3, generator=g) * 0.01
    height = verts[..., 2] + transl[..., 2:3]  # plane z = 0, no rotation
    x = {"verts_local": verts, "global_orient": torch.zeros(2, 2, 3), "transl": transl}
    labels = {"contact": height < 0.01, "contact_valid": torch.ones(2, 2, 778, dtype=torch.bool),
              "pressure": 50.0 * (-height).clamp_min(0), "pressure_valid": torch.ones(2, 2, 778, dtype=torch.bool)}
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=200)
    for step in range(200):
        loss = hope_loss(model(x), labels)["loss"]
        if step == 0:
            assert loss.item() > 1.0
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    assert loss.item() < 0.05, loss.item()  # starts near 1.7 (BCE + L1 in kPa)


def test_force_is_force_scale_times_softplus_and_the_gate_is_unchanged():
    torch.manual_seed(0)
    plain, scaled = VertexFormer(tiny()), VertexFormer(tiny(force_scale=25.0))
    scaled.load_state_dict(plain.state_dict())
    a, b = plain(batch()), scaled(batch())
    torch.testing.assert_close(b["force"], 25.0 * a["force"])
    torch.testing.assert_close(b["gate"], torch.sigmoid(a["contact_logit"]))
    torch.testing.assert_close(b["pressure"], b["gate"] * b["force"])
