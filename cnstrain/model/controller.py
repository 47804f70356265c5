"""The neural controller: RoPE self attention over the fused patch tokens, then one of two heads
giving the normalised velocity as a log-norm and a direction (paper, "Supervision"):
v = sigma(l) dir / |dir|.

- ``"pooled"`` (the paper's): mean pooling and a linear layer giving (l, dir).
- ``"error"``: the velocity is linear in the match displacements, as image-based visual servoing
  is (v = -L^+ (s - s*)), with gains the tokens choose. Each patch i predicts a 6 x 2 gain G_i
  and a weight logit a_i; with e_i the displacement of its match (normalised image units) and
  w_i its visibility,

      v = sum_i softmax_i(a_i + log w_i) [w_i > 0] G_i e_i,   l = sigma^-1(|v|),   dir = v.

  Zero displacement gives zero velocity whatever the tokens: the controller cannot keep moving
  once the images agree, and per-patch noise in the matches averages out in the weighted sum.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import Block
from .config import CONTROLLER_HEADS
from .precision import full_precision
from .rope import grid_rotations, patch_positions
from .velocity import sigma_inv


class Controller(nn.Module):
    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float = 4.0, rope_theta: float = 100.0,
                 head: str = "pooled"):
        super().__init__()
        if head not in CONTROLLER_HEADS:
            raise ValueError(f"controller head must be one of {CONTROLLER_HEADS}, got {head!r}")
        self.heads, self.rope_theta, self.kind = heads, rope_theta, head
        self.blocks = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(width)
        if head == "pooled":
            self.head = nn.Linear(width, 7)
        else:
            self.gain = nn.Linear(width, 12)
            self.attend = nn.Linear(width, 1)

    def forward(self, fused: torch.Tensor, displacement: torch.Tensor | None = None,
                weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """fused [B, C, H16, W16] -> (log_norm [B], direction [B, 6], not unit length).

        The ``"error"`` head also reads ``displacement`` [B, N, 2] (each current patch's match
        minus its centre, normalised image units: x, y in [-1, 1] over the image) and
        ``weight`` [B, N] in [0, 1] (its visibility; 0: not seen)."""
        h16, w16 = fused.shape[-2:]
        x = fused.flatten(2).transpose(1, 2)  # [B, N, C]
        angles = grid_rotations(h16, w16, x.shape[-1] // self.heads, self.rope_theta, x.device)
        for blk in self.blocks:
            x = blk(x, angles)
        x = self.norm(x)
        if self.kind == "pooled":
            out = self.head(x.mean(dim=1)).float()  # [B, 7]
            return out[:, 0], out[:, 1:]
        if displacement is None or weight is None:
            raise ValueError("the 'error' controller head needs the matches' displacement and weight")
        with full_precision(x.device.type):
            B, N = x.shape[:2]
            gain = self.gain(x.float()).view(B, N, 6, 2)
            logit = self.attend(x.float()).squeeze(-1) + torch.log(weight.float().clamp_min(1e-6))
            alpha = torch.softmax(logit, dim=1) * (weight > 0)  # [B, N]; an unseen patch adds nothing
            v = ((gain @ displacement.float().unsqueeze(-1)).squeeze(-1) * alpha.unsqueeze(-1)).sum(dim=1)  # [B, 6]
            return sigma_inv(v.norm(dim=-1)), v


def displacements(match_xy: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Match minus patch centre, [B, N, 2], in normalised image units (the image spans [-1, 1]
    along each axis), from matches ``match_xy`` [B, N, 2] in desired patch units (NaN -> 0)."""
    h16, w16 = grid
    centres = patch_positions(h16, w16, match_xy.device)
    scale = torch.tensor([2.0 / w16, 2.0 / h16], device=match_xy.device)
    return (torch.nan_to_num(match_xy.float(), nan=0.0) - centres) * scale * torch.isfinite(match_xy).all(-1, keepdim=True)
