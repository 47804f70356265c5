"""Translation equivariance of P: shift the content of both images by whole patches and P
shifts with it, its channels unchanged (interior patches).

The score matrices come from a synthetic scene: a smooth match field m (current patch centre ->
matched desired point) and a compactly supported bump around m(x_c) over the desired patches.
Shifting the content of both images by s gives the field m'(x) = m(x - s) + s. "Interior"
patches are those whose bump, and every anchor window the bump reaches, stays inside the
desired image at both positions: there the paper's normalisation (sum of kernel weights over
the particles in view) is unaffected by the image border, and P must be exactly equivariant.
"""


import pytest
import torch

from cnstrain.model.representation import representation_S, splat_to_anchors

BUMP = 1.6  # bump radius (patches): each row of S spreads over ~8 desired patches


def match_field(x, y):
    """A smooth, non-trivial warp (patch units): translation plus a gentle swirl."""
    return x + 1.3 + 0.4 * torch.sin(0.7 * y), y - 0.8 + 0.3 * torch.cos(0.5 * x)


def scores(H, W, shift):
    sx, sy = shift
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    xc, yc = xs.flatten() + 0.5, ys.flatten() + 0.5
    mx, my = match_field(xc - sx, yc - sy)
    mx, my = mx + sx, my + sy
    d2 = (xc[None, :] - mx[:, None]) ** 2 + (yc[None, :] - my[:, None]) ** 2  # [N_c, N_d]
    bump = torch.clamp(1 - d2 / BUMP**2, min=0) ** 2
    S = bump / bump.sum(-1, keepdim=True).clamp(min=1e-300)
    return S[None], (mx, my)


def interior(H, W, K, matches):
    mx, my = matches
    reach_x = BUMP + 3 * (2 * W / K)  # bump, then an anchor within 1.5 g, then its window of 1.5 g
    reach_y = BUMP + 3 * (2 * H / K)
    return (mx - reach_x >= 0) & (mx + reach_x <= W) & (my - reach_y >= 0) & (my + reach_y <= H)


@pytest.mark.parametrize("H,W,K,shift", [(16, 16, 32, (2, 1)), (14, 20, 40, (-1, 2)), (12, 12, 48, (1, -2))])
def test_P_shifts_with_the_content(H, W, K, shift):
    S0, m0 = scores(H, W, (0, 0))
    S1, m1 = scores(H, W, shift)
    P0 = splat_to_anchors(S0, (H, W), K)[0]  # [K*K, H, W]
    P1 = splat_to_anchors(S1, (H, W), K)[0]
    sx, sy = shift
    ok0 = interior(H, W, K, m0).view(H, W)
    ok1 = interior(H, W, K, m1).view(H, W)
    checked = 0
    for h in range(H):
        for w in range(W):
            h1, w1 = h + sy, w + sx
            if 0 <= h1 < H and 0 <= w1 < W and ok0[h, w] and ok1[h1, w1]:
                torch.testing.assert_close(P1[:, h1, w1], P0[:, h, w], rtol=0, atol=1e-12)
                checked += 1
    assert checked >= 4, "too few interior patches for the test to mean anything"
    # Not trivially so: P differs between interior patches (the swirl changes the displacement).
    inner = P0.permute(1, 2, 0)[ok0]  # [n, K*K]
    assert (inner - inner[0]).abs().max() > 0.1 * inner.abs().max()


def test_S_representation_is_not_equivariant():
    # The same check on the S ablation fails: a shift moves the peak across its channels.
    H, W, K, (sx, sy) = 16, 16, 16, (2, 1)
    R0 = representation_S(scores(H, W, (0, 0))[0].float(), (H, W), K)[0]
    R1 = representation_S(scores(H, W, (sx, sy))[0].float(), (H, W), K)[0]
    diff = (R1[:, 6 + sy, 6 + sx] - R0[:, 6, 6]).abs().max()
    assert diff > 0.1 * R0[:, 6, 6].abs().max()
