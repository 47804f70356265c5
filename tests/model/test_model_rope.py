"""2-D axial RoPE: attention logits depend on relative patch positions only, in both axes."""

import torch

from cnstrain.model.rope import apply_rope, patch_positions, rope_angles


def test_logits_depend_on_relative_position_only():
    gen = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 16, dtype=torch.float64, generator=gen)
    pos = torch.tensor([[1.5, 2.5], [4.5, 0.5]])
    shifted = pos + torch.tensor([3.0, -2.0])

    def logit(p):
        a = rope_angles(p, 16).double()
        rq, rk = apply_rope(q[None], a[:1]), apply_rope(k[None], a[1:])
        return (rq * rk).sum()

    torch.testing.assert_close(logit(shifted), logit(pos))
    # ...and do depend on it, along x and along y separately.
    assert abs(logit(pos + torch.tensor([[1.0, 0.0], [0.0, 0.0]])) - logit(pos)) > 1e-3
    assert abs(logit(pos + torch.tensor([[0.0, 1.0], [0.0, 0.0]])) - logit(pos)) > 1e-3


def test_rotation_keeps_norms_and_dtype():
    x = torch.randn(2, 3, 12, 8).to(torch.bfloat16)
    a = rope_angles(patch_positions(3, 4), 8)
    y = apply_rope(x, a)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float().norm(dim=-1), x.float().norm(dim=-1), rtol=2e-2, atol=1e-2)
