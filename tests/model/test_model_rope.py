"""2-D axial RoPE: attention logits depend on relative patch positions only, in both axes."""

import torch

from cnstrain.model.rope import apply_rope, grid_rotations, patch_positions, rope_angles, rope_rotations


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


def test_complex_product_matches_the_cos_sin_closed_form():
    """apply_rope (one complex product) against the rotation written out with cos and sin, in
    fp64 and in fp32, for real angles and for rope_rotations alike, on a non-contiguous input
    (a transposed [B, N, heads, D] view, as the attention hands it over)."""
    from cnstrain.model.rope import rope_rotations

    gen = torch.Generator().manual_seed(3)
    pos = patch_positions(4, 5)
    for dtype in (torch.float64, torch.float32):
        x = torch.randn(2, 20, 3, 16, dtype=dtype, generator=gen).transpose(1, 2)  # [B, heads, N, D]
        a = rope_angles(pos, 16).to(dtype)
        x1, x2 = x[..., 0::2], x[..., 1::2]
        slow = torch.stack([x1 * torch.cos(a) - x2 * torch.sin(a), x1 * torch.sin(a) + x2 * torch.cos(a)], -1).flatten(-2)
        for angles in (a, rope_rotations(pos, 16)):
            y = apply_rope(x, angles)
            assert y.dtype == dtype and y.shape == x.shape
            exact = dtype == torch.float64 and not angles.is_complex()  # rope_rotations are complex64
            torch.testing.assert_close(y, slow, rtol=0, atol=1e-12 if exact else 1e-5)


def test_gradient_flows_through_the_rotation():
    x = torch.randn(1, 2, 6, 8, dtype=torch.float64, requires_grad=True)
    a = rope_angles(patch_positions(2, 3), 8).double()
    torch.autograd.gradcheck(lambda t: apply_rope(t, a), (x,))


def test_grid_rotations_are_computed_once_and_equal_the_direct_ones():
    a = grid_rotations(5, 7, 16, 100.0, torch.device("cpu"))
    assert grid_rotations(5, 7, 16, 100.0, torch.device("cpu")) is a  # cached
    assert not a.requires_grad and not a.is_inference()
    torch.testing.assert_close(a, rope_rotations(patch_positions(5, 7), 16, 100.0), rtol=0, atol=0)
    assert not torch.equal(grid_rotations(7, 5, 16, 100.0, torch.device("cpu")), a[:35])  # another grid, other angles
    with torch.inference_mode():  # first asked for inside inference mode, still usable with autograd after
        b = grid_rotations(3, 3, 8, 50.0, torch.device("cpu"))
    x = torch.randn(1, 9, 8, requires_grad=True)
    apply_rope(x, b).sum().backward()
    assert x.grad is not None


def test_patch_positions_are_a_fresh_copy_of_the_closed_form():
    """The cached grid is handed out as a copy: a caller writing into it changes no later call."""
    expected = torch.tensor([[c + 0.5, r + 0.5] for r in range(3) for c in range(5)])
    first = patch_positions(3, 5)
    assert torch.equal(first, expected) and first.dtype == torch.float32
    first += 100.0
    assert torch.equal(patch_positions(3, 5, "cpu"), expected)
    with torch.inference_mode():
        inside = patch_positions(3, 5)
    assert torch.equal(inside, expected)
    assert not patch_positions(3, 5).is_inference()  # usable with autograd after an inference-mode call


def test_rope_runs_in_fp32_under_autocast():
    """Under bf16 autocast the rotation is computed in fp32 on the bf16 input and handed back in
    bf16: exactly what it gives outside autocast."""
    x = torch.randn(2, 4, 12, 8).to(torch.bfloat16)
    a = grid_rotations(3, 4, 8)
    ref = apply_rope(x, a)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = apply_rope(x, a)
    assert inside.dtype == torch.bfloat16 and torch.equal(inside, ref)
