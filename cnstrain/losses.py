"""The training loss (paper, "Supervision"): L1 on the log-norm plus 1 - cos on the direction,
weighted 1 : 1 (the paper gives no weights; both terms are O(1) at the start of training)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .model.network import ServoOutput
from .model.velocity import sigma_inv


def servo_loss(pred: ServoOutput, v_target: torch.Tensor, weight_norm: float = 1.0, weight_dir: float = 1.0):
    """(total, loss_norm, loss_dir), batch means, fp32.

    ``v_target`` [B, 6] is the normalised label v* (PBVS in the unit world, canonical camera).
    loss_norm = |sigma^-1(|v*|) - l|; loss_dir = 1 - cos(v*, dir). A zero label has no
    direction: its cosine is taken as 0 (a constant 1 with no gradient), its norm term still
    pulls l to sigma^-1(1e-12).
    """
    with torch.autocast(device_type=v_target.device.type, enabled=False):
        v = v_target.float()
        loss_norm = (sigma_inv(v.norm(dim=-1)) - pred.log_norm.float()).abs().mean()
        loss_dir = (1.0 - F.cosine_similarity(pred.direction.float(), v, dim=-1, eps=1e-12)).mean()
        return weight_norm * loss_norm + weight_dir * loss_dir, loss_norm, loss_dir
