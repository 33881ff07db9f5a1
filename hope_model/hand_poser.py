"""The hand-local vertices VertexFormer reads: MANO posed per sample with its track's side and left model.

`HandPoser` (a torch module) holds the right layer and both left models (hope_data.mano.LEFT_MODELS) and
poses whole batches of clips at once; `prepare_batch` (hope_model.data) calls it.
"""
from __future__ import annotations

import torch
from torch import nn


class HandPoser(nn.Module):
    """Hand-local vertices: MANO posed with zero global orientation and zero translation.

    Holds the right layer and both left models (hope_data.mano.LEFT_MODELS); each sample uses its
    track's side and, for a left hand, the model its betas belong to (`left_as_released`).
    """

    def __init__(self, mano_dir, device="cpu"):
        super().__init__()
        from hope_data.mano import get_layer, resolve_mano_dir

        mano_dir = resolve_mano_dir(mano_dir)
        self.right = get_layer(mano_dir, "right", device=device)
        self.left = get_layer(mano_dir, "left", device=device, left_model="fixed")
        self.left_released = get_layer(mano_dir, "left", device=device, left_model="as-released")

    def _groups(self, is_left, left_as_released):
        """(layer, mask) over the flattened samples: right, left "fixed", left "as-released"."""
        left = is_left.bool()
        released = left & (left_as_released.bool() if left_as_released is not None else torch.zeros_like(left))
        return ((self.right, ~left), (self.left, left & ~released), (self.left_released, released))

    def _pose(self, layer, hand_pose, betas):
        zeros = torch.zeros(hand_pose.shape[0], 3, dtype=hand_pose.dtype, device=hand_pose.device)
        return layer(global_orient=zeros, hand_pose=hand_pose, betas=betas, transl=zeros).vertices

    @torch.no_grad()
    def canonical_vertices(self) -> torch.Tensor:
        """The flat, zero-shape right template (vertex v is the same anatomical point on both sides)."""
        zeros = torch.zeros(1, 45)
        return self._pose(self.right, zeros, torch.zeros(1, 10))[0].cpu()

    @torch.no_grad()
    def rest_wrist(self, betas, is_left, left_as_released=None) -> torch.Tensor:
        """betas (B,T,10), is_left (B,) -> (B,T,3): the rest wrist joint J0, MANO's centre of global rotation."""
        out = torch.empty(*betas.shape[:-1], 3, device=betas.device)
        released = left_as_released.reshape(-1) if left_as_released is not None else None
        for layer, mask in self._groups(is_left.reshape(-1), released):
            if mask.any():  # J0 is linear in betas (hope_data.mano.rest_wrist_joint)
                j = layer.J_template[0, :3] + betas[mask].float() @ layer.J_shapedirs[:, :3]
                out[mask] = j.to(out.dtype)
        return out

    @torch.no_grad()
    def forward(self, hand_pose, betas, is_left, left_as_released=None) -> torch.Tensor:
        """hand_pose (B,T,45), betas (B,T,10), is_left (B,), left_as_released (B,) or None -> (B,T,778,3)."""
        b, t = hand_pose.shape[:2]
        flat_pose, flat_betas = hand_pose.reshape(b * t, 45).float(), betas.reshape(b * t, 10).float()
        per_frame = lambda x: x.reshape(b, 1).expand(b, t).reshape(-1)  # noqa: E731
        released = per_frame(left_as_released) if left_as_released is not None else None
        verts = torch.empty(b * t, 778, 3, device=hand_pose.device)
        for layer, mask in self._groups(per_frame(is_left), released):
            if mask.any():
                verts[mask] = self._pose(layer, flat_pose[mask], flat_betas[mask]).to(verts.dtype)
        return verts.reshape(b, t, 778, 3)
