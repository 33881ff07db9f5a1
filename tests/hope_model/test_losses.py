"""The paper's per-frame loss by hand, the pooled variant, learned unit scales, the force-head gradient."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hope_model.data import SourceInfo
from hope_model.losses import UnitScales, hope_loss, loss_denominators
from hope_model.train import initial_scales, plan_units

V = 778
LN2 = math.log(2.0)
BCE_NEG_2 = 2.0 + math.log1p(math.exp(-2.0))  # -log(1 - sigmoid(2))


def three_frames():
    """One clip, three frames, a few labelled vertices each (all others unlabelled)."""
    logit = torch.zeros(1, 3, V)
    logit[0, 0, 1] = 2.0
    contact = torch.zeros(1, 3, V, dtype=torch.bool)
    contact[0, 0, 0] = True
    contact_valid = torch.zeros(1, 3, V, dtype=torch.bool)
    contact_valid[0, 0, :2] = True  # frame 0: vertex 0 (contact, logit 0), vertex 1 (no contact, logit 2)
    contact_valid[0, 1, :4] = True  # frame 1: four vertices at logit 0
    # frame 2: no contact label at all
    pred, label = torch.zeros(1, 3, V), torch.zeros(1, 3, V)
    pressure_valid = torch.zeros(1, 3, V, dtype=torch.bool)
    pred[0, 0, 0], label[0, 0, 0] = 1.0, 2.0  # frame 0: |1 - 2| = 1 on its one labelled vertex
    pressure_valid[0, 0, 0] = True
    pred[0, 2, 0], label[0, 2, 2] = 3.0, 3.0  # frame 2: errors 3, 0, 3 on three labelled vertices
    pressure_valid[0, 2, :3] = True
    # frame 1: no pressure label
    outputs = {"contact_logit": logit, "pressure": pred}
    batch = {"contact": contact, "contact_valid": contact_valid, "pressure": label, "pressure_valid": pressure_valid}
    return outputs, batch


def test_per_frame_loss_by_hand():
    outputs, batch = three_frames()
    loss = hope_loss(outputs, batch, lambda_c=2.0, lambda_p=0.5)
    frame0, frame1 = (LN2 + BCE_NEG_2) / 2, LN2
    # mean over the frames whose set is non-empty: frame 2 (no contact label) and frame 1 (no pressure) drop out
    assert loss["loss_contact"].item() == pytest.approx((frame0 + frame1) / 2)
    assert loss["loss_pressure"].item() == pytest.approx((1.0 + 2.0) / 2)
    assert loss["loss"].item() == pytest.approx(2.0 * (frame0 + frame1) / 2 + 0.5 * 1.5)
    assert loss_denominators(batch).tolist() == [2.0, 2.0]


def test_pooled_loss_by_hand():
    outputs, batch = three_frames()
    loss = hope_loss(outputs, batch, normalisation="pooled")
    assert loss["loss_contact"].item() == pytest.approx((LN2 + BCE_NEG_2 + 4 * LN2) / 6)
    assert loss["loss_pressure"].item() == pytest.approx((1.0 + 3.0 + 0.0 + 3.0) / 4)
    assert loss_denominators(batch, "pooled").tolist() == [6.0, 4.0]


def test_a_60_vertex_frame_weighs_as_much_as_a_778_vertex_frame():
    pred, label = torch.zeros(2, 1, V), torch.zeros(2, 1, V)
    valid = torch.zeros(2, 1, V, dtype=torch.bool)
    valid[0, 0, :60] = True  # a PVDB-like frame: 60 labelled vertices, each off by 1 kPa
    label[0, 0, :60] = 1.0
    valid[1, 0, :] = True  # an OpenTouch-like frame: all 778, exact
    outputs = {"contact_logit": torch.zeros(2, 1, V), "pressure": pred}
    batch = {"contact": torch.zeros(2, 1, V, dtype=torch.bool), "contact_valid": torch.zeros(2, 1, V, dtype=torch.bool),
             "pressure": label, "pressure_valid": valid}
    assert hope_loss(outputs, batch)["loss_pressure"].item() == pytest.approx(0.5)
    assert hope_loss(outputs, batch, normalisation="pooled")["loss_pressure"].item() == pytest.approx(60 / 838)


def test_no_label_anywhere_gives_zero_not_nan():
    outputs, batch = three_frames()
    for key in ("contact_valid", "pressure_valid"):
        batch[key] = torch.zeros_like(batch[key])
    batch["pressure"][0, 1, 5] = float("nan")  # an unlabelled entry never reaches the sum
    loss = hope_loss(outputs, batch)
    assert loss["loss"].item() == 0.0 and loss["loss_contact"].item() == 0.0 and loss["loss_pressure"].item() == 0.0


def test_label_scale_compares_kpa_with_kpa():
    pred = torch.full((2, 1, V), 20.0)
    label = torch.tensor([20.0, 0.5]).reshape(2, 1, 1).expand(2, 1, V).clone()  # kPa, relative
    valid = torch.ones(2, 1, V, dtype=torch.bool)
    outputs = {"contact_logit": torch.zeros(2, 1, V), "pressure": pred}
    batch = {"contact": torch.zeros(2, 1, V, dtype=torch.bool), "contact_valid": valid, "pressure": label,
             "pressure_valid": valid}
    assert hope_loss(outputs, batch, label_scale=torch.tensor([1.0, 40.0]))["loss_pressure"].item() == pytest.approx(0.0)
    assert hope_loss(outputs, batch, label_scale=torch.tensor([1.0, 30.0]))["loss_pressure"].item() == pytest.approx(2.5)


def test_contact_force_gradient_keeps_the_value_and_routes_the_gradient():
    g = torch.Generator().manual_seed(0)
    logit = torch.randn(1, 2, V, generator=g)
    force = torch.rand(1, 2, V, generator=g).mul(10).requires_grad_()
    gate = torch.sigmoid(logit)
    contact = torch.rand(1, 2, V, generator=g) > 0.8
    batch = {"contact": contact, "contact_valid": torch.ones(1, 2, V, dtype=torch.bool),
             "pressure": torch.where(contact, 30.0, 0.0), "pressure_valid": torch.ones(1, 2, V, dtype=torch.bool)}
    outputs = {"contact_logit": logit, "force": force, "gate": gate, "pressure": gate * force}
    plain = hope_loss(outputs, batch, force_gradient="all")
    routed = hope_loss(outputs, batch, force_gradient="contact")
    assert routed["loss"].item() == pytest.approx(plain["loss"].item(), rel=1e-6)
    (grad_plain,) = torch.autograd.grad(plain["loss"], force)
    (grad_routed,) = torch.autograd.grad(routed["loss"], force)
    assert (grad_routed[~contact] == 0).all() and (grad_plain[~contact] > 0).all()  # plain: push the force down
    torch.testing.assert_close(grad_routed[contact], grad_plain[contact])


def test_conditional_force_gradient_keeps_the_value_and_fits_the_force_to_the_labels():
    """force_gradient=conditional: the paper's L1 value; the force head's gradient is that of
    |force - label| at contact vertices only (not scaled by the gate); the gate's is the plain one."""
    g = torch.Generator().manual_seed(1)
    logit = torch.randn(1, 2, V, generator=g).requires_grad_()
    force = torch.rand(1, 2, V, generator=g).mul(60).requires_grad_()
    contact = torch.rand(1, 2, V, generator=g) > 0.8
    label = torch.where(contact, 30.0, 0.0)
    batch = {"contact": contact, "contact_valid": torch.ones(1, 2, V, dtype=torch.bool), "pressure": label,
             "pressure_valid": torch.ones(1, 2, V, dtype=torch.bool)}

    def outputs():
        gate = torch.sigmoid(logit)
        return {"contact_logit": logit, "force": force, "gate": gate, "pressure": gate * force}

    plain = hope_loss(outputs(), batch, force_gradient="all")
    cond = hope_loss(outputs(), batch, force_gradient="conditional")
    assert cond["loss"].item() == pytest.approx(plain["loss"].item(), rel=1e-6)
    grad_force, grad_logit = torch.autograd.grad(cond["loss_pressure"], (force, logit))
    n = 2 * V  # per-frame mean over the frame's labelled vertices, then over the 2 frames: 1 / (2 V)
    expected = torch.where(contact, torch.sign(force.detach() - label) / n, torch.zeros(()))
    torch.testing.assert_close(grad_force, expected)
    (plain_logit,) = torch.autograd.grad(hope_loss(outputs(), batch, force_gradient="all")["loss_pressure"], logit)
    torch.testing.assert_close(grad_logit, plain_logit)


def test_unit_scales_learn_only_what_is_learned():
    scales = UnitScales(["native", "fixed", "learned"], [1.0, 5.0, 2.0], groups=[0, 1, 2, 2, 0])
    torch.testing.assert_close(scales(torch.tensor([0, 1, 2, 3, 4])), torch.tensor([1.0, 5.0, 2.0, 2.0, 1.0]))
    scales(torch.tensor([0, 1, 2, 3])).sum().backward()
    assert scales.log_scale.grad.tolist()[2] == pytest.approx(2 * 2.0)  # d/dtheta of 2 exp(theta) at ln 2
    assert scales.log_scale.grad.tolist()[:2] == [0.0, 0.0]


def _heights(rng, n, low):
    return rng.uniform(low, 0.02, n)


def test_a_learned_unit_scale_recovers_a_known_scale():
    """Two sources, one physics (p = K (6 mm - h)+): kPa for one, kPa / 40 for the other, with
    shallower presses in the relative one so that matching medians (the start) is off. A model
    shared by both, trained with the learned scale, ends within 5 % of 40 kPa per unit."""
    rng = np.random.default_rng(0)
    n, k_kpa_per_m, truth = 200, 4000.0, 40.0  # 200 points per source (the loss takes any vertex count)
    h = np.stack([_heights(rng, n, -0.006), _heights(rng, n, 0.001)])
    p = k_kpa_per_m * np.clip(0.006 - h, 0, None)
    labels = torch.tensor(np.stack([p[0], p[1] / truth]), dtype=torch.float32).reshape(2, 1, n)
    contact = labels > torch.tensor([1.0, 1.0 / truth]).reshape(2, 1, 1)
    valid = torch.ones(2, 1, n, dtype=torch.bool)
    batch = {"contact": contact, "contact_valid": valid, "pressure": labels, "pressure_valid": valid,
             "source": torch.tensor([0, 1])}
    infos = [SourceInfo(name="pv", path="pv", pressure_unit="kPa"), SourceInfo(name="ot", path="ot", pressure_unit="relative")]
    plan = plan_units(infos, [None, "learned"])
    stats = [{"contact_pressure_median": float(labels[i][contact[i]].median())} for i in range(2)]
    force_scale, start = initial_scales(plan, stats)
    assert plan.kinds == ["native", "learned"] and plan.names == ["native", "ot"]
    assert force_scale == pytest.approx(stats[0]["contact_pressure_median"])
    assert abs(start[1] / truth - 1) > 0.3  # the start is far off
    scales = UnitScales(["native", "learned"], [1.0, start[1]], plan.groups)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(1, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1))
    x = torch.tensor(h, dtype=torch.float32).reshape(2, 1, n, 1) * 100.0
    opt = torch.optim.Adam([{"params": net.parameters()}, {"params": [scales.log_scale], "lr": 5e-2}], lr=1e-2)
    for _ in range(1000):
        pressure = torch.nn.functional.softplus(net(x).squeeze(-1)) * force_scale
        loss = hope_loss({"contact_logit": torch.zeros(2, 1, n), "pressure": pressure}, batch, lambda_c=0.0,
                         label_scale=scales(batch["source"]))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(scales.per_group()[1].detach()) == pytest.approx(truth, rel=0.05)
