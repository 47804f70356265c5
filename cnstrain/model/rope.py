"""2-D axial rotary position embedding (RoPE) over the patch grid (Heo et al. 2024, "axial").

A head of dimension D is read as D/2 pairs of channels. The first D/4 pairs rotate by angles
proportional to the patch column x, the last D/4 by the patch row y, with frequencies
theta^(-4k/D), k = 0 .. D/4 - 1. The dot product of a rotated query at p and a rotated key at
q then depends on p - q only, which makes attention translation-equivariant and lets the
network run at any resolution. Positions are in patch units. Under autocast RoPE runs in fp32.
"""

from __future__ import annotations

import torch


def patch_positions(h16: int, w16: int, device=None) -> torch.Tensor:
    """Patch-centre coordinates [N, 2] (x = column + 0.5, y = row + 0.5) in patch units,
    row-major (i = row * W16 + column), fp32."""
    ys, xs = torch.meshgrid(
        torch.arange(h16, dtype=torch.float32, device=device),
        torch.arange(w16, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1) + 0.5


def rope_angles(pos: torch.Tensor, head_dim: int, theta: float = 100.0) -> torch.Tensor:
    """Rotation angles [N, head_dim / 2] for positions [N, 2] (fp32)."""
    if head_dim % 4:
        raise ValueError(f"2-D RoPE needs a head dimension divisible by 4, got {head_dim}")
    n_freq = head_dim // 4
    freqs = theta ** (-torch.arange(n_freq, dtype=torch.float32, device=pos.device) / n_freq)
    pos = pos.float()
    return torch.cat([pos[:, :1] * freqs, pos[:, 1:2] * freqs], dim=-1)


def apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate x [..., N, D] by angles [N, D/2]; computed in fp32, returned in x's dtype.

    Channel pairs are (2m, 2m + 1)."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        xf = x.float()
        x1, x2 = xf[..., 0::2], xf[..., 1::2]
        cos, sin = torch.cos(angles), torch.sin(angles)
        out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)
    return out.to(x.dtype)
