"""The fast separable P equals the literal loop of the paper's formula, and the scatter version."""

import pytest
import torch

from cnstrain.model.representation import (
    splat_to_anchors,
    splat_to_anchors_reference,
    splat_to_anchors_scatter,
)

SHAPES = [(4, 4, 4), (3, 5, 6), (5, 2, 3), (4, 6, 8), (1, 3, 2), (6, 6, 5), (2, 7, 16)]


def random_scores(B, H, W, gen, softmax=True):
    logits = 3.0 * torch.randn(B, H * W, H * W, dtype=torch.float64, generator=gen)
    return torch.softmax(logits, dim=-1) if softmax else logits.exp()


@pytest.mark.parametrize("H,W,K", SHAPES)
def test_fast_equals_reference(H, W, K):
    gen = torch.Generator().manual_seed(H * 100 + W * 10 + K)
    for softmax in (True, False):  # rows summing to 1, and arbitrary positive particles
        S = random_scores(2, H, W, gen, softmax)
        fast = splat_to_anchors(S, (H, W), K)
        ref = splat_to_anchors_reference(S, (H, W), K)
        assert fast.shape == (2, K * K, H, W) and fast.dtype == torch.float64
        torch.testing.assert_close(fast, ref, rtol=0, atol=1e-6 * float(S.max()))


@pytest.mark.parametrize("H,W,K", SHAPES)
def test_scatter_equals_fast(H, W, K):
    S = random_scores(3, H, W, torch.Generator().manual_seed(K))
    torch.testing.assert_close(splat_to_anchors_scatter(S, (H, W), K), splat_to_anchors(S, (H, W), K),
                               rtol=0, atol=1e-12)


def test_empty_anchors_are_zero_and_reached_ones_average():
    # A uniform S gives the kernel-weighted mean of a constant: the constant where some
    # particle is in range, 0 where none is (the reference decides which is which).
    H, W, K = 4, 5, 8
    S = torch.full((1, H * W, H * W), 1.0 / (H * W), dtype=torch.float64)
    P = splat_to_anchors(S, (H, W), K)
    reached = splat_to_anchors_reference(torch.ones_like(S), (H, W), K) > 0
    assert 0 < reached.sum() < reached.numel()
    torch.testing.assert_close(P[reached], torch.full_like(P[reached], 1.0 / (H * W)))
    assert torch.all(P[~reached] == 0)
