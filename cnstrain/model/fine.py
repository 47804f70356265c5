"""Fine features: a small stride-16 CNN per image, fused with the representation by a few
convolutions. The CNN sees pixels the ViT's patches average away, which the paper credits for
the final precision."""

from __future__ import annotations

import torch
from torch import nn


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(min(8, cout), cout),
        nn.GELU(),
    )


class FineCNN(nn.Module):
    """[B, 3, H, W] normalised image -> [B, width, H16, W16] (four stride-2 3 x 3 convolutions)."""

    def __init__(self, width: int = 32):
        super().__init__()
        w1, w2 = max(width // 4, 8), max(width // 2, 8)
        self.net = nn.Sequential(_conv(3, w1, 2), _conv(w1, w2, 2), _conv(w2, width, 2), _conv(width, width, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Fusion(nn.Module):
    """Fuse the representation [B, R, H16, W16], both images' fine features [B, 2 Cf, H16, W16]
    and the patch coordinates [B, 2, H16, W16] (x, y in [-1, 1]: the controller must know
    *where* a displacement is to tell a rotation from a translation) into [B, C, H16, W16]."""

    def __init__(self, rep_channels: int, fine_width: int, width: int):
        super().__init__()
        self.rep_in = nn.Conv2d(rep_channels, width, 1)
        self.fuse = nn.Sequential(_conv(width + 2 * fine_width + 2, width, 1), _conv(width, width, 1))

    def forward(self, rep, fine_cur, fine_des, coords):
        return self.fuse(torch.cat([self.rep_in(rep), fine_cur, fine_des, coords], dim=1))
