"""P is differentiable in S: autograd's gradient matches finite differences."""

import pytest
import torch

from cnstrain.model.representation import representation_S, splat_to_anchors


@pytest.mark.parametrize("H,W,K", [(3, 3, 4), (2, 4, 3)])
def test_gradcheck_splat(H, W, K):
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, H * W, H * W, dtype=torch.float64, generator=gen, requires_grad=True)
    # Through the softmax too, as in the network.
    assert torch.autograd.gradcheck(lambda x: splat_to_anchors(torch.softmax(x, -1), (H, W), K), (logits,))


def test_gradcheck_score_resampling():
    S = torch.rand(1, 6, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: representation_S(x, (2, 3), 4), (S,))
