"""What the controller is conditioned on: P (the paper's), S, or M, all built from the score
matrix S [B, N_c, N_d] of one image pair on a shared patch grid (H16, W16).

Coordinates are in patch units: patch (row h, column w) has its centre at x = (w + 0.5,
h + 0.5); patch index i = h * W16 + w. For current patch i and desired patch k the particle
sits at f = x_d^k - x_c^i (integer offsets in (-W16, W16) x (-H16, H16)) and carries S[i, k].

P (paper, "Probabilistic Matching Representation"): K x K anchors with spacing
g = (2 W16 / K, 2 H16 / K) placed at cell centres over [-W16, W16] x [-H16, H16]:
x_a^j = (-W16 + g_x (j_x + 0.5), -H16 + g_y (j_y + 0.5)), j = j_y K + j_x. Then

    P[i, j] = sum_k S[i, k] Kern((f_ik - x_a^j) / g) / sum_k Kern((f_ik - x_a^j) / g)

with Kern(a) = kappa(a_x) kappa(a_y) the quadratic B-spline (support |a| < 1.5). The kernel is
separable and the particles sit on a lattice, so for current patch (h, w), with
A_x[w, j_x, k_x] = kappa((k_x - w - a_jx) / g_x) and A_y likewise,

    numerator   = A_y[h] S_(h, w) A_x[w]^T     (S_(h, w) = row i of S as an H16 x W16 image)
    denominator = (A_y[h] 1) (A_x[w] 1)^T      (geometry only: an outer product)

two batched matmuls and no scatter. Anchors no particle reaches (denominator below
EMPTY_ANCHOR_EPS, which only happens at exactly zero up to rounding) get P = 0; the
denominator does not depend on S, so no gradient flows through this choice.

The kernel argument is computed as the integer (K (f + W16) - W16 (2 j + 1)) over 2 W16, so
anchor-particle distances of exactly 1.5 g give kappa = 0 exactly, not a rounding residue.

P is translation-equivariant exactly where the anchor windows a patch's matches reach are in
view; near the border the denominator sums the kernel over the particles in view only, which
depends on the patch position (docs/model.md).
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F

from .precision import full_precision

EMPTY_ANCHOR_EPS = 1e-12
"""Anchors whose summed kernel weight is at most this have no particle in range: P = 0."""


def bspline2(a: torch.Tensor) -> torch.Tensor:
    """The quadratic B-spline kappa(a): 0.75 - a^2 (|a| < 0.5), 0.5 (1.5 - |a|)^2 (|a| < 1.5), else 0."""
    a = a.abs()
    return torch.where(a < 0.5, 0.75 - a * a, torch.where(a < 1.5, 0.5 * (1.5 - a) ** 2, torch.zeros_like(a)))


def axis_kernel(n: int, K: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """A[i, j, k] = kappa((x_d^k - x_c^i - a_j) / g) [n, K, n] along one axis of n patches."""
    i = torch.arange(n, device=device).view(n, 1, 1)
    j = torch.arange(K, device=device).view(1, K, 1)
    k = torch.arange(n, device=device).view(1, 1, n)
    arg = (K * (k - i + n) - n * (2 * j + 1)).to(dtype) / (2 * n)  # exact integer numerator
    return bspline2(arg)


def _safe_inverse(den: torch.Tensor) -> torch.Tensor:
    """1 / den where den > EMPTY_ANCHOR_EPS, else 0 (no division by zero, no NaN gradient)."""
    full = den > EMPTY_ANCHOR_EPS
    return torch.where(full, 1.0 / torch.where(full, den, torch.ones_like(den)), torch.zeros_like(den))


def splat_to_anchors(S: torch.Tensor, grid: tuple[int, int], K: int) -> torch.Tensor:
    """The paper's P: S [B, N_c, N_d] on grid (H16, W16) -> P [B, K*K, H16, W16].

    Channel j = j_y K + j_x is anchor (j_y, j_x); computed in S's dtype (fp32 at least:
    under autocast it runs in fp32). Differentiable in S.
    """
    H, W = grid
    B = S.shape[0]
    with full_precision(S.device.type):
        if S.dtype not in (torch.float32, torch.float64):
            S = S.float()
        Ax_t, Ay, inverse = _splat_kernels(H, W, K, S.dtype, S.device)
        S5 = S.reshape(B, H, W, H, W)  # [B, h_c, w_c, h_d, w_d]
        T = torch.matmul(S5, Ax_t)  # [B, h_c, w_c, h_d, j_x]: contract w_d
        num = torch.matmul(Ay, T)  # [B, h_c, w_c, j_y, j_x]: contract h_d
        P = num * inverse
        return P.reshape(B, H, W, K * K).permute(0, 3, 1, 2)


@lru_cache(maxsize=32)
def _splat_kernels(H: int, W: int, K: int, dtype: torch.dtype, device: torch.device):
    """The constants of :func:`splat_to_anchors` for a grid, computed once (read-only; a
    closed loop splats every step): the x kernel transposed [W, W, K], the y kernel [H, 1, K,
    H] and the safe inverse of the anchors' summed weights [H, W, K, K]."""
    with torch.no_grad(), torch.inference_mode(False):
        Ax = axis_kernel(W, K, dtype, device)  # [W, K, W]
        Ay = axis_kernel(H, K, dtype, device)  # [H, K, H]
        den = Ay.sum(-1)[:, None, :, None] * Ax.sum(-1)[None, :, None, :]  # [h_c, w_c, j_y, j_x]
        return Ax.transpose(1, 2), Ay.unsqueeze(1), _safe_inverse(den)


def splat_to_anchors_reference(S: torch.Tensor, grid: tuple[int, int], K: int) -> torch.Tensor:
    """Slow, literal P: loops over batch, current patch and anchor (tests only)."""
    H, W = grid
    B, N, _ = S.shape
    gx, gy = 2.0 * W / K, 2.0 * H / K
    xs = torch.tensor([[w + 0.5, h + 0.5] for h in range(H) for w in range(W)], dtype=torch.float64)
    anchors = [(-W + gx * (jx + 0.5), -H + gy * (jy + 0.5)) for jy in range(K) for jx in range(K)]
    P = torch.zeros(B, K * K, H, W, dtype=S.dtype)
    for b in range(B):
        for i in range(N):
            f = xs - xs[i]  # [N_d, 2]: x_d^k - x_c^i
            for j, (ax, ay) in enumerate(anchors):
                weight = bspline2((f[:, 0] - ax) / gx) * bspline2((f[:, 1] - ay) / gy)
                den = weight.sum()
                if den > EMPTY_ANCHOR_EPS:
                    P[b, j, i // W, i % W] = (S[b, i].double() * weight).sum() / den
    return P


def splat_to_anchors_scatter(S: torch.Tensor, grid: tuple[int, int], K: int) -> torch.Tensor:
    """P by a vectorised particle-to-grid scatter (index_add), as MPM codes do it: every
    particle adds to its 3 x 3 nearest anchors. Same result as :func:`splat_to_anchors`; kept
    as the benchmark's comparison point."""
    H, W = grid
    B, dev = S.shape[0], S.device

    def axis_targets(n):
        # For current c and desired d along one axis: 3 candidate anchors and their weights.
        c = torch.arange(n, device=dev).view(n, 1, 1)
        d = torch.arange(n, device=dev).view(1, n, 1)
        u2n = K * (d - c + n) - n  # 2n * (continuous anchor index u)
        j = torch.div(u2n + n, 2 * n, rounding_mode="floor") + torch.tensor([-1, 0, 1], device=dev)  # round(u) +- 1
        w = bspline2((u2n - 2 * n * j).to(S.dtype) / (2 * n))
        valid = (j >= 0) & (j < K)
        return j.clamp(0, K - 1), w * valid  # [n, n, 3]

    jy, wy = axis_targets(H)  # [h_c, h_d, 3]
    jx, wx = axis_targets(W)  # [w_c, w_d, 3]
    # Broadcast to [h_c, w_c, h_d, w_d, 3 (y), 3 (x)].
    wgt = wy[:, None, :, None, :, None] * wx[None, :, None, :, None, :]
    hc = torch.arange(H, device=dev).view(H, 1, 1, 1, 1, 1)
    wc = torch.arange(W, device=dev).view(1, W, 1, 1, 1, 1)
    target = ((hc * W + wc) * K + jy[:, None, :, None, :, None]) * K + jx[None, :, None, :, None, :]
    target = target.expand(H, W, H, W, 3, 3).reshape(-1)
    den = torch.zeros(H * W * K * K, dtype=S.dtype, device=dev).index_add_(0, target, wgt.reshape(-1))
    values = (S.reshape(B, H, W, H, W, 1, 1) * wgt).reshape(B, -1)
    num = torch.zeros(B, H * W * K * K, dtype=S.dtype, device=dev).index_add_(1, target, values)
    P = num * _safe_inverse(den)
    return P.view(B, H, W, K * K).permute(0, 3, 1, 2)


def representation_P(S: torch.Tensor, grid: tuple[int, int], K: int) -> torch.Tensor:
    """P scaled by N16 [B, K*K, H16, W16]: the ratio of the splatted probability to that of a
    uniform S (a uniform S gives 1 at every reached anchor). The scale makes the values, not
    only the channel count, comparable across image sizes (P itself shrinks as 1 / N16)."""
    return splat_to_anchors(S, grid, K) * (grid[0] * grid[1])


def representation_S(S: torch.Tensor, grid: tuple[int, int], K: int) -> torch.Tensor:
    """The S ablation [B, K*K, H16, W16]: each row of S as an H16 x W16 image, resampled
    bilinearly to K x K (align_corners=False), scaled by N16 like P. Not translation-equivariant:
    a shift of both images moves the peak across channels."""
    H, W = grid
    B = S.shape[0]
    with full_precision(S.device.type):
        S = S if S.dtype in (torch.float32, torch.float64) else S.float()
        s = F.interpolate(S.reshape(B * H * W, 1, H, W), size=(K, K), mode="bilinear", align_corners=False)
        return s.reshape(B, H, W, K * K).permute(0, 3, 1, 2) * (H * W)


def representation_M(S: torch.Tensor, grid: tuple[int, int], patch_xy: torch.Tensor) -> torch.Tensor:
    """The M ablation [B, 4, H16, W16]: the explicit match {x_c^i, x_c->d^i} of every current
    patch, x_c->d^i = sum_k S[i, k] x_d^k, both scaled to [-1, 1] over the image.

    ``patch_xy`` [N, 2] are the patch centres (x, y) in patch units."""
    H, W = grid
    B = S.shape[0]
    with full_precision(S.device.type):
        xy = patch_xy.to(torch.float32 if S.dtype != torch.float64 else S.dtype)
        matched = S.to(xy.dtype) @ xy  # [B, N, 2]
        half = torch.tensor([W / 2.0, H / 2.0], dtype=xy.dtype, device=xy.device)
        m = torch.cat([(xy / half - 1).expand(B, -1, -1), matched / half - 1], dim=-1)  # [B, N, 4]
        return m.transpose(1, 2).reshape(B, 4, H, W)


def representation_channels(kind: str, K: int) -> int:
    return 4 if kind == "M" else K * K
