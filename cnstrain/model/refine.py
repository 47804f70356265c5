"""Sub-patch refinement of the coarse matches (the fine level of detector-free matchers).

The score matrix places each current patch's match on the 16-pixel patch grid; the controller
needs more (docs/results.md: on exact matches it servoes 20/20, on the nearest patch centre
6/20). The refiner looks again at stride-4 features of both images:

    query   q_i   = current fine features at the centre of current patch i   (bilinear)
    window  k_io  = desired fine features at c_i + o, o on a (2r+1)^2 lattice of spacing
                    1/4 patch around the coarse match c_i (the centre of argmax_k S[i, k])
    refined x_i   = c_i + sum_o softmax_o(q_i . k_io / sqrt(C)) o

so a match that the coarse level puts within r/4 patches of the truth (r = 4: one patch, what
``val_match_acc`` counts) can be moved onto it. Positions are in desired patch units, as the
ground truth ``match_xy`` (cnsdata.geometry.correspondence), and the refined matches feed the
controller as the bilinear score matrix a perfect matcher would give (matching.true_score_matrix),
each row weighted by the predicted visibility of its patch.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .fine import _conv

FINE_STRIDE = 4
"""Pixels per cell of the refiner's feature map."""


class FineMatcher(nn.Module):
    """Stride-4 features [B, width, H/4, W/4] of a normalised image, and the refinement of
    coarse matches from them (:meth:`refine`)."""

    def __init__(self, width: int = 32, radius: int = 4):
        super().__init__()
        self.radius = radius
        w1 = max(width // 2, 8)
        # Receptive field 23 px: enough to tell apart the points of a one-patch window.
        self.net = nn.Sequential(_conv(3, w1, 2), _conv(w1, width, 2), _conv(width, width, 1), _conv(width, width, 1),
                                 nn.Conv2d(width, width, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    def offsets(self, patch: int, device=None) -> torch.Tensor:
        """The window lattice o [(2r+1)^2, 2] in patch units (x, y), row-major over (y, x)."""
        step = FINE_STRIDE / patch
        r = torch.arange(-self.radius, self.radius + 1, device=device, dtype=torch.float32) * step
        oy, ox = torch.meshgrid(r, r, indexing="ij")
        return torch.stack([ox.reshape(-1), oy.reshape(-1)], dim=-1)

    def refine(self, fine_cur: torch.Tensor, fine_des: torch.Tensor, coarse_xy: torch.Tensor, grid: tuple[int, int],
               patch: int) -> torch.Tensor:
        """fine_cur, fine_des [B, C, H/4, W/4]; coarse_xy [B, N, 2] (desired patch units, no
        gradient needed) -> refined matches [B, N, 2] (desired patch units), differentiable in
        the features. Window points outside the image read zeros (grid_sample's padding)."""
        H16, W16 = grid
        B, C = fine_cur.shape[:2]
        with torch.autocast(device_type=fine_cur.device.type, enabled=False):
            fc, fd = fine_cur.float(), fine_des.float()
            # Patch units -> grid_sample's [-1, 1] (align_corners=False: -1 is the image's left edge).
            scale = torch.tensor([2.0 / W16, 2.0 / H16], device=fc.device)
            ys, xs = torch.meshgrid(torch.arange(H16, device=fc.device), torch.arange(W16, device=fc.device), indexing="ij")
            centres = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1).float() + 0.5  # [N, 2]
            q = F.grid_sample(fc, (centres * scale - 1).view(1, 1, -1, 2).expand(B, -1, -1, -1), align_corners=False)
            q = q.view(B, C, -1).transpose(1, 2)  # [B, N, C]
            o = self.offsets(patch, fc.device)  # [M, 2]
            pts = coarse_xy.detach().float().unsqueeze(2) + o  # [B, N, M, 2]
            k = F.grid_sample(fd, pts * scale - 1, align_corners=False)  # [B, C, N, M]
            logits = torch.einsum("bnc,bcnm->bnm", q, k) / math.sqrt(C)
            return coarse_xy.detach().float() + torch.softmax(logits, dim=-1) @ o


def argmax_centres(S: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Centre (x, y) in patch units of each row's most probable desired patch, [B, N, 2]."""
    W16 = grid[1]
    best = S.argmax(dim=-1)
    return torch.stack([(best % W16).float() + 0.5, (best // W16).float() + 0.5], dim=-1)
