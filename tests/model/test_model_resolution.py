"""Resolution agnostic: P has K x K channels at every image size, and (N16-scaled) the same
values for the same matching at two sizes.

The exact case: the desired image equals the current one, so S is the identity (each patch
matches itself, the particle at displacement 0). At the centre patch every anchor window that
a particle reaches is fully in view, the kernel sums are g_x and g_y, and the scaled P is
K^2 kappa(a_x / g_x) kappa(a_y / g_y) / 4 whatever the grid. The raw splat shrinks as 1 / N16.
"""

import pytest
import torch

from cnstrain.model.representation import bspline2, representation_P, splat_to_anchors


@pytest.mark.parametrize("grid", [(8, 8), (16, 16), (6, 10), (32, 32)])
def test_channel_count_does_not_depend_on_size(grid):
    N = grid[0] * grid[1]
    S = torch.softmax(torch.randn(1, N, N, generator=torch.Generator().manual_seed(0)), -1)
    assert representation_P(S, grid, 8).shape == (1, 64, *grid)


def test_identity_matching_gives_the_same_P_at_two_sizes():
    K = 8
    P = {}
    raw = {}
    for n in (8, 16, 32):
        S = torch.eye(n * n, dtype=torch.float64)[None]
        P[n] = representation_P(S, (n, n), K)[0, :, n // 2, n // 2]
        raw[n] = splat_to_anchors(S, (n, n), K)[0, :, n // 2, n // 2]
    torch.testing.assert_close(P[16], P[8], rtol=0, atol=1e-9)
    torch.testing.assert_close(P[32], P[8], rtol=0, atol=1e-9)
    # The closed form: anchors at (j + 0.5 - K/2) g; displacement 0.
    u = torch.arange(K, dtype=torch.float64) + 0.5 - K / 2
    expected = (K**2 / 4) * (bspline2(u)[:, None] * bspline2(u)[None, :]).flatten()
    torch.testing.assert_close(P[8], expected, rtol=0, atol=1e-9)
    assert expected.count_nonzero() == 4
    torch.testing.assert_close(raw[8], 4 * raw[16], rtol=0, atol=1e-9)
