"""2-D axial rotary position embedding (RoPE) over the patch grid (Heo et al. 2024, "axial").

A head of dimension D is read as D/2 pairs of channels. The first D/4 pairs rotate by angles
proportional to the patch column x, the last D/4 by the patch row y, with frequencies
theta^(-4k/D), k = 0 .. D/4 - 1. The dot product of a rotated query at p and a rotated key at
q then depends on p - q only, which makes attention translation-equivariant and lets the
network run at any resolution. Positions are in patch units. Under autocast RoPE runs in fp32.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from .precision import full_precision


def patch_positions(h16: int, w16: int, device=None) -> torch.Tensor:
    """Patch-centre coordinates [N, 2] (x = column + 0.5, y = row + 0.5) in patch units,
    row-major (i = row * W16 + column), fp32: a fresh copy of the grid's, which is computed once
    (a closed-loop step asks for it some eight times)."""
    return _patch_positions(h16, w16, None if device is None else torch.device(device)).clone()


@lru_cache(maxsize=64)
def _patch_positions(h16: int, w16: int, device: torch.device | None) -> torch.Tensor:
    with torch.no_grad(), torch.inference_mode(False):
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


def rope_rotations(pos: torch.Tensor, head_dim: int, theta: float = 100.0) -> torch.Tensor:
    """The unit complex numbers exp(i angle) [N, head_dim / 2] (complex64) of
    :func:`rope_angles`: what :func:`apply_rope` multiplies by. A stack of blocks computes them
    once and hands them to every block."""
    angles = rope_angles(pos, head_dim, theta)
    return torch.polar(torch.ones_like(angles), angles)


@lru_cache(maxsize=64)
def grid_rotations(h16: int, w16: int, head_dim: int, theta: float = 100.0, device=None) -> torch.Tensor:
    """:func:`rope_rotations` of the patch centres of an h16 x w16 grid, computed once per grid,
    head dimension, theta and device and shared by every call after (a closed loop asks for
    the same grid several times a step). Read-only: the caller must not write into it."""
    with torch.no_grad(), torch.inference_mode(False):
        return rope_rotations(patch_positions(h16, w16, device), head_dim, theta)


def apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate x [..., N, D] by ``angles`` [N, D/2] (real angles, or their unit complex numbers
    from :func:`rope_rotations`); computed in fp32 (fp64 for fp64 input), returned in x's dtype.

    Channel pairs are (2m, 2m + 1): pair m, read as the complex number x_2m + i x_2m+1, is
    multiplied by exp(i angle_m), i.e. (x_2m cos - x_2m+1 sin, x_2m sin + x_2m+1 cos), in one
    complex product (an order of magnitude faster on a CPU than the same with cos, sin and a
    stack of the two halves)."""
    # (dtype conversions only where they convert: a step rotates some forty tensors, and each
    # call of a no-op conversion still costs a dispatch)
    with full_precision(x.device.type):
        real = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.promote_types(x.dtype, torch.float32)
        rot = angles if angles.is_complex() else torch.polar(torch.ones_like(angles, dtype=real), angles.to(real))
        pairs = (x if x.dtype == real else x.to(real)).reshape(*x.shape[:-1], -1, 2)
        if pairs.stride(-1) != 1 or any(s % 2 for s in pairs.stride()[:-1]) or pairs.storage_offset() % 2:
            pairs = pairs.contiguous()
        z = torch.view_as_complex(pairs)
        out = torch.view_as_real(z * (rot if rot.dtype == z.dtype else rot.to(z.dtype))).flatten(-2)
    return out if out.dtype == x.dtype else out.to(x.dtype)
