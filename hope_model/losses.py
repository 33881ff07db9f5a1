"""The training objective: BCE on contact over Omega^c plus L1 on pressure over Omega^p."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def hope_loss(
    outputs: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    lambda_c: float = 1.0,
    lambda_p: float = 1.0,
    *,
    normaliser: dict[str, torch.Tensor] | None = None,
    contact_pos_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Mean BCE over contact_valid and mean L1 over pressure_valid (B,T,778 masks).

    Contact-only samples have pressure_valid all False, so they add nothing to the L1 term.
    An empty mask gives a zero term (not NaN). `normaliser` (counts of valid entries summed over
    every DDP rank) makes the per-rank sums add up to the mean over the joined batch.
    `contact_pos_weight` > 1 weights the (rare) contact vertices in the BCE; 1 is the paper's loss.
    """
    contact_valid = batch["contact_valid"]
    pressure_valid = batch["pressure_valid"]
    logit = outputs["contact_logit"]
    pos_weight = None if contact_pos_weight == 1.0 else torch.tensor(contact_pos_weight, dtype=logit.dtype,
                                                                      device=logit.device)
    bce = F.binary_cross_entropy_with_logits(logit, batch["contact"].to(logit.dtype), reduction="none",
                                             pos_weight=pos_weight)
    l1 = (outputs["pressure"] - batch["pressure"]).abs()
    bce_sum = (bce * contact_valid).sum()
    l1_sum = (l1 * pressure_valid).sum()
    if normaliser is None:
        n_c, n_p = contact_valid.sum(), pressure_valid.sum()
    else:
        n_c, n_p = normaliser["contact"], normaliser["pressure"]
    loss_c = bce_sum / n_c.clamp_min(1)
    loss_p = l1_sum / n_p.clamp_min(1)
    return {"loss": lambda_c * loss_c + lambda_p * loss_p, "loss_contact": loss_c, "loss_pressure": loss_p}
