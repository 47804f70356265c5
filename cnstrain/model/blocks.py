"""The transformer block shared by the backbone, the matcher and the controller.

Pre-norm (x + attn(norm(x)), x + mlp(norm(x))), multi-head attention with 2-D axial RoPE on
queries and keys. The same block does self attention (context = x) and cross attention
(context = the other image's tokens, with their own positions).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import nn

from .rope import apply_rope


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, context, angles_x, angles_ctx):
        """x [B, N, C] attends to context [B, M, C]; angles [N, C/heads/2], [M, ...]."""
        B, N, C = x.shape
        M = context.shape[1]
        q = self.q(x).view(B, N, self.heads, -1).transpose(1, 2)  # [B, h, N, d]
        k, v = self.kv(context).view(B, M, 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # [B, h, M, d]
        q, k = apply_rope(q, angles_x), apply_rope(k, angles_ctx)
        out = F.scaled_dot_product_attention(q, k, v)  # [B, h, N, d]
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x, angles, context=None, angles_ctx=None):
        """x [B, N, C] -> [B, N, C]; self attention when ``context`` is None."""
        h = self.norm1(x)
        if context is None:
            x = x + self.attn(h, h, angles, angles)
        else:
            x = x + self.attn(h, self.norm1(context), angles, angles_ctx)
        return x + self.mlp(self.norm2(x))
