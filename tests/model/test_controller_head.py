"""The "error" controller head: a velocity linear in the match displacements, with gains and
weights chosen by the tokens (cnstrain.model.controller). Checked against a per-patch loop,
for zero output at zero displacement, for linearity in the displacements at fixed tokens, and
through the whole network in each of the three places its matches come from."""

import pytest
import torch

from cnstrain.losses import servo_loss
from cnstrain.model import CNSNet, ModelConfig
from cnstrain.model.controller import Controller, displacements
from cnstrain.model.rope import patch_positions
from cnstrain.model.velocity import sigma_inv

TINY = dict(image_size=32, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=2,
            fine_width=8, controller_width=32, controller_depth=1, controller_head="error")


def controller_and_tokens(seed=0):
    torch.manual_seed(seed)
    ctrl = Controller(32, 1, 2, head="error").eval()
    return ctrl, torch.randn(2, 32, 3, 4)


def test_error_head_equals_a_per_patch_sum():
    ctrl, fused = controller_and_tokens()
    e, w = torch.randn(2, 12, 2), torch.rand(2, 12)
    log_norm, v = ctrl(fused, e, w)
    with torch.no_grad():  # the same sum, written out patch by patch
        x = fused.flatten(2).transpose(1, 2)
        from cnstrain.model.rope import rope_angles
        angles = rope_angles(patch_positions(3, 4), 16, ctrl.rope_theta)
        for blk in ctrl.blocks:
            x = blk(x, angles)
        x = ctrl.norm(x)
        for b in range(2):
            logits = [float(ctrl.attend(x[b, i])) + float(torch.log(w[b, i])) for i in range(12)]
            z = torch.tensor(logits).exp()
            want = sum(z[i] / z.sum() * (ctrl.gain(x[b, i]).view(6, 2) @ e[b, i]) for i in range(12))
            torch.testing.assert_close(v[b], want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(log_norm, sigma_inv(v.norm(dim=-1)))


def test_error_head_is_zero_at_zero_displacement_and_linear_in_it():
    ctrl, fused = controller_and_tokens(1)
    e, w = torch.randn(2, 12, 2), torch.rand(2, 12)
    with torch.no_grad():
        assert ctrl(fused, torch.zeros_like(e), w)[1].abs().max() == 0
        v1, v2 = ctrl(fused, e, w)[1], ctrl(fused, -0.3 * e, w)[1]
        torch.testing.assert_close(v2, -0.3 * v1, atol=1e-6, rtol=1e-5)
        e2 = torch.randn_like(e)
        torch.testing.assert_close(ctrl(fused, e + e2, w)[1], v1 + ctrl(fused, e2, w)[1], atol=1e-5, rtol=1e-5)


def test_error_head_ignores_unseen_patches():
    """A patch of weight 0 (not seen) adds nothing, whatever its displacement."""
    ctrl, fused = controller_and_tokens(2)
    e, w = torch.randn(2, 12, 2), torch.rand(2, 12) + 0.1
    w[:, 5] = 0.0
    e2 = e.clone()
    e2[:, 5] += 100.0
    with torch.no_grad():
        torch.testing.assert_close(ctrl(fused, e, w)[1], ctrl(fused, e2, w)[1], atol=1e-5, rtol=1e-5)


def test_displacements_in_normalised_image_units():
    centres = patch_positions(2, 4)[None]  # [1, 8, 2]
    m = centres.clone()
    m[0, 0] += torch.tensor([1.0, 0.5])  # one patch right, half a patch down
    m[0, 3] = float("nan")
    d = displacements(m, (2, 4))
    torch.testing.assert_close(d[0, 0], torch.tensor([2 / 4, 0.5 * 2 / 2]))
    assert d[0, 1:].abs().max() == 0


@pytest.mark.parametrize("kind", [dict(matches_from="truth"), dict(refine=True, refine_width=8, refine_crop=16), {}],
                         ids=["truth", "refined", "expectation"])
def test_error_head_through_the_network(kind):
    """Forward and backward in each mode; with the true matches at the patch centres (the
    images agree) the truth policy commands exactly zero."""
    torch.manual_seed(0)
    net = CNSNet(ModelConfig(**TINY, **kind))
    gen = torch.Generator().manual_seed(3)
    cur, des = (torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=gen) for _ in range(2))
    truth = patch_positions(2, 2)[None].repeat(2, 1, 1) + 0.3 * torch.randn(2, 4, 2, generator=gen)
    out = net(cur, des, truth)
    servo_loss(out, torch.randn(2, 6))[0].backward()
    assert torch.isfinite(out.velocity()).all()
    assert net.controller.gain.weight.grad.abs().sum() > 0 and net.fusion.rep_in.weight.grad.abs().sum() > 0
    if kind.get("matches_from") == "truth":
        with torch.no_grad():
            still = net(cur, des, patch_positions(2, 2)[None].repeat(2, 1, 1))
        assert still.velocity().abs().max() == 0


def test_unknown_controller_head_is_refused():
    with pytest.raises(ValueError, match="controller_head"):
        ModelConfig(controller_head="mean")


@pytest.mark.parametrize("head", ["error", "pooled"])
def test_control_on_the_networks_own_matches_is_its_forward(head):
    """CNSNet.control (the controller on given matches) fed the network's own refined matches
    and weights gives exactly what the forward pass gives."""
    from cnstrain.model import CNSNet, ModelConfig

    torch.manual_seed(0)
    net = CNSNet(ModelConfig(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
                             fine_width=8, controller_width=32, controller_depth=1, refine=True, refine_width=8,
                             refine_crop=16, controller_head=head)).eval()
    torch.nn.init.normal_(net.refiner.net[-1].weight, std=0.1)
    cur, des = (torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8) for _ in range(2))
    with torch.no_grad():
        out = net(cur, des)
        ln, d = net.control(cur, des, out.refined_xy, torch.sigmoid(out.visibility_logit))
        ln2, d2 = net.control(cur, des, out.refined_xy + 0.3, torch.sigmoid(out.visibility_logit))
    assert torch.allclose(ln, out.log_norm, atol=1e-6) and torch.allclose(d, out.direction, atol=1e-6)
    assert not torch.allclose(d2, d, atol=1e-4)  # it does read the matches it is given
