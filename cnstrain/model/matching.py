"""The matching transformer (LoFTR / GMFlow style) and the score matrix.

Self layers let each image's patches talk among themselves; cross layers let each patch of
one image attend to all patches of the other. Both images go through the same weights; in a
cross layer both are updated from the other's *previous* features (symmetric, as GMFlow).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .blocks import Block
from .precision import full_precision
from .rope import grid_rotations


class MatchingTransformer(nn.Module):
    def __init__(self, width: int, heads: int, layers: tuple[str, ...], mlp_ratio: float = 4.0,
                 rope_theta: float = 100.0):
        super().__init__()
        self.kinds = tuple(layers)
        self.heads, self.rope_theta = heads, rope_theta
        self.layers = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in self.kinds])

    @property
    def lead(self) -> int:
        """How many self layers come before the first cross layer: they see one image alone."""
        return next((i for i, kind in enumerate(self.kinds) if kind != "self"), len(self.kinds))

    def own(self, f: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """Features [M, N, C] of single images through the leading self layers (:attr:`lead`),
        which do not read the other image of a pair: a closed loop computes them once for a
        goal image, and once a step for a current image it matches twice, and hands them to
        :meth:`forward` (``cur_own`` / ``des_own``). Row for row what :meth:`forward` computes
        for them inside a batch of pairs."""
        angles = grid_rotations(*grid, f.shape[-1] // self.heads, self.rope_theta, f.device)
        for layer in self.layers[:self.lead]:
            f = layer(f, angles)
        return f

    def forward(self, f_cur: torch.Tensor, f_des: torch.Tensor, grid: tuple[int, int], cur_own: bool = False,
                des_own: bool = False):
        """f_cur, f_des [B, N, C] (same grid (H16, W16)) -> the same, made distinctive;
        ``cur_own`` / ``des_own``: that side is given through the leading self layers already
        (:meth:`own`), so only the layers from the first cross layer on run on it."""
        B = f_cur.shape[0]
        angles = grid_rotations(*grid, f_cur.shape[-1] // self.heads, self.rope_theta, f_cur.device)
        start = 0
        if cur_own or des_own:  # each side through the leading layers where it is not yet
            f_cur = f_cur if cur_own else self.own(f_cur, grid)
            f_des = f_des if des_own else self.own(f_des, grid)
            start = self.lead
        x = torch.cat([f_cur, f_des], dim=0)  # [2B, N, C]: both images in one call
        for kind, layer in zip(self.kinds[start:], self.layers[start:]):
            if kind == "self":
                x = layer(x, angles)
            else:
                other = torch.cat([x[B:], x[:B]], dim=0)  # the other image of each pair
                x = layer(x, angles, context=other, angles_ctx=angles)
        return x[:B], x[B:]


def score_matrix(f_cur: torch.Tensor, f_des: torch.Tensor, temperature: float = 1.0, return_log: bool = False):
    """Score matrix and dual-softmax confidence, in fp32 even under autocast.

    f_cur [B, N_c, C], f_des [B, N_d, C] ->
      S [B, N_c, N_d] = softmax_d(F_c F_d^T / (sqrt(C) temperature)) (rows sum to 1), and
      confidence [B, N_c]: C^i = sum_j S_c->d[i, j] S_d->c[i, j] (the second softmax over
      current patches), the weights of the gravity centres;
      with ``return_log``, also log S [B, N_c, N_d] (log-softmax: finite where S underflows),
      what the matching loss reads.
    """
    with full_precision(f_cur.device.type):
        fc, fd = f_cur.float(), f_des.float()
        logits = fc @ fd.transpose(1, 2) / (math.sqrt(fc.shape[-1]) * temperature)
        log_S = torch.log_softmax(logits, dim=-1)
        S = log_S.exp()
        confidence = (S * torch.softmax(logits, dim=-2)).sum(dim=-1)
    return (S, confidence, log_S) if return_log else (S, confidence)


def bilinear_targets(match_xy: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(target distribution over desired patches [B, N, N_d], seen mask [B, N]): each true
    landing point's mass spread bilinearly over the four patch centres around it (centres at
    (w + 0.5, h + 0.5); beyond the outer centres the mass stays on the border patches), so
    the expected centre under the target is the landing point itself wherever it lies
    between centres: sub-patch position survives in S."""
    H16, W16 = grid
    seen = torch.isfinite(match_xy).all(dim=-1)
    u = torch.nan_to_num(match_xy, nan=0.5) - 0.5  # centre coordinates
    i0 = u.floor()
    frac = (u - i0).float()
    i0 = i0.long()
    q = torch.zeros(*match_xy.shape[:2], H16 * W16, dtype=torch.float32, device=match_xy.device)
    for dy in (0, 1):
        wy = frac[..., 1] if dy else 1.0 - frac[..., 1]
        row = (i0[..., 1] + dy).clamp(0, H16 - 1)
        for dx in (0, 1):
            wx = frac[..., 0] if dx else 1.0 - frac[..., 0]
            col = (i0[..., 0] + dx).clamp(0, W16 - 1)
            q.scatter_add_(-1, (row * W16 + col).unsqueeze(-1), (wx * wy).unsqueeze(-1))
    return q, seen


def true_score_matrix(match_xy: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """A perfect matcher's S and confidence from ground-truth landing points ``match_xy``
    [B, N, 2] (desired patch units, NaN: not seen): each seen row of S is the landing point's
    bilinear spread (:func:`bilinear_targets`, sub-patch position kept), an unseen row is zero
    (nothing to splat); confidence is 1 where seen, 0 elsewhere."""
    q, seen = bilinear_targets(match_xy, grid)
    return q * seen.unsqueeze(-1), seen.float()
