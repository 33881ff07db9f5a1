"""Table 4's "RGB only" / "Video": model.use_pose=false with model.use_global_transform=false leaves only e_v
(a fixed vector per vertex) and the image; use_pose=false alone still reads the global orientation and translation."""
from __future__ import annotations

import torch

from hope_model.config import ModelConfig
from hope_model.model import VertexFormer


def _batch(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"verts_local": torch.randn(1, 2, 778, 3, generator=g) * 0.05,
            "global_orient": torch.randn(1, 2, 3, generator=g), "transl": torch.randn(1, 2, 3, generator=g)}


def test_rgb_only_tokens_ignore_every_hand_input():
    torch.manual_seed(0)
    model = VertexFormer(ModelConfig(dim=8, layers=1, heads=2, use_rgb=False, use_pose=False,
                                     use_global_transform=False, use_temporal=False))
    a, b = model.tokens(_batch(1)), model.tokens(_batch(2))
    assert torch.equal(a, b)
    # and it is e_v + W_v(template) for every frame: computed here from the parameters
    want = model.vertex_embed + model.vertex_proj(model.canonical_vertices * model.cfg.vertex_scale)
    assert torch.allclose(a[0, 0], want) and torch.allclose(a[0, 1], want)


def test_use_pose_false_alone_keeps_the_global_transform():
    torch.manual_seed(0)
    model = VertexFormer(ModelConfig(dim=8, layers=1, heads=2, use_rgb=False, use_pose=False, use_temporal=False))
    a, b = model.tokens(_batch(1)), model.tokens(_batch(2))
    assert not torch.allclose(a, b)
    x = _batch(1)
    x["verts_local"] = _batch(2)["verts_local"]  # the pose is not read
    assert torch.equal(model.tokens(x), a)
