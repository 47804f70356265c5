"""Coarse features: a patch-16 ViT with 2-D axial RoPE, trained from scratch by default.

Input: normalised images [B, 3, H, W] (H, W multiples of the patch). Output: coarse features
F [B, N, C] with N = H16 * W16 tokens in row-major order (i = row * W16 + column), C = width.
No class token and no absolute position embedding: RoPE alone carries positions, so the same
weights run at any resolution.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import Block
from .rope import grid_rotations

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class RopeViT(nn.Module):
    """The small backbone. ``mean``/``std`` are the per-channel normalisation it expects."""

    mean = IMAGENET_MEAN
    std = IMAGENET_STD

    def __init__(self, width: int, depth: int, heads: int, patch: int = 16, mlp_ratio: float = 4.0,
                 rope_theta: float = 100.0):
        super().__init__()
        self.patch, self.heads, self.rope_theta = patch, heads, rope_theta
        self.patch_embed = nn.Conv2d(3, width, kernel_size=patch, stride=patch)
        self.blocks = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(width)
        self.out_dim = width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [B, H16 * W16, C]."""
        x = self.patch_embed(x)  # [B, C, H16, W16]
        h16, w16 = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)  # [B, N, C]
        angles = grid_rotations(h16, w16, x.shape[-1] // self.heads, self.rope_theta, x.device)
        for blk in self.blocks:
            x = blk(x, angles)
        return self.norm(x)
