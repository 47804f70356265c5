"""The neural controller: RoPE self attention over the fused patch tokens, mean pooling, and
a linear head giving the normalised velocity as a log-norm and a direction (paper,
"Supervision"): v = sigma(l) dir / |dir|."""

from __future__ import annotations

import torch
from torch import nn

from .blocks import Block
from .rope import patch_positions, rope_angles


class Controller(nn.Module):
    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float = 4.0, rope_theta: float = 100.0):
        super().__init__()
        self.heads, self.rope_theta = heads, rope_theta
        self.blocks = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, 7)

    def forward(self, fused: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """fused [B, C, H16, W16] -> (log_norm [B], direction [B, 6], not unit length)."""
        h16, w16 = fused.shape[-2:]
        x = fused.flatten(2).transpose(1, 2)  # [B, N, C]
        angles = rope_angles(patch_positions(h16, w16, x.device), x.shape[-1] // self.heads, self.rope_theta)
        for blk in self.blocks:
            x = blk(x, angles)
        out = self.head(self.norm(x.mean(dim=1))).float()  # [B, 7]
        return out[:, 0], out[:, 1:]
