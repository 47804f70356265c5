"""The velocity encoding, in torch: v = sigma(l) dir / |dir| (cnsdata.geometry.pbvs holds the
numpy twin)."""

from __future__ import annotations

import torch

MIN_NORM = 1e-12
"""As cnsdata.geometry.pbvs.MIN_NORM: norms below it count as zero."""


def sigma(x: torch.Tensor) -> torch.Tensor:
    """exp(x - 1) for x <= 1, x for x > 1 (continuous, slope 1 at x = 1)."""
    return torch.where(x <= 1.0, torch.exp(torch.clamp(x, max=1.0) - 1.0), x)


def sigma_inv(y: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`sigma` for y > 0: log(y) + 1 for y <= 1, y for y > 1."""
    y = torch.clamp(y, min=MIN_NORM)
    return torch.where(y <= 1.0, torch.log(torch.clamp(y, max=1.0)) + 1.0, y)


def velocity(log_norm: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Normalised velocity [B, 6] from log_norm [B] and direction [B, 6] (any length; a zero
    direction gives a zero velocity)."""
    n = direction.norm(dim=-1, keepdim=True)
    unit = torch.where(n > MIN_NORM, direction / torch.clamp(n, min=MIN_NORM), torch.zeros_like(direction))
    return sigma(log_norm).unsqueeze(-1) * unit
