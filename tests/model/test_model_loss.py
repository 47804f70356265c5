"""The velocity encoding and the loss, against cnsdata's numpy implementation and closed forms."""

import numpy as np
import torch

from cnsdata.geometry import decode_velocity, sigma as np_sigma, sigma_inv as np_sigma_inv
from cnstrain.losses import servo_loss
from cnstrain.model import ServoOutput, sigma, sigma_inv, velocity


def output(log_norm, direction):
    B = log_norm.shape[0]
    return ServoOutput(log_norm, direction, torch.zeros(B, 1, 1), torch.zeros(B, 1), (1, 1))


def test_sigma_matches_numpy():
    x = torch.linspace(-6, 4, 101, dtype=torch.float64)
    np.testing.assert_allclose(sigma(x).numpy(), np_sigma(x.numpy()), rtol=1e-12)
    y = torch.logspace(-8, 1, 101, dtype=torch.float64)
    np.testing.assert_allclose(sigma_inv(y).numpy(), np_sigma_inv(y.numpy()), rtol=1e-12)
    np.testing.assert_allclose(sigma(sigma_inv(y)).numpy(), y.numpy(), rtol=1e-12)


def test_velocity_matches_decode_velocity():
    gen = torch.Generator().manual_seed(0)
    l = 3 * torch.randn(16, dtype=torch.float64, generator=gen)
    d = torch.randn(16, 6, dtype=torch.float64, generator=gen)
    d[3] = 0  # zero direction -> zero velocity
    v = velocity(l, d).numpy()
    for i in range(16):
        np.testing.assert_allclose(v[i], decode_velocity(float(l[i]), d[i].numpy()), atol=1e-12)


def test_loss_is_zero_for_the_exact_prediction():
    v = torch.randn(8, 6, generator=torch.Generator().manual_seed(1))
    pred = output(sigma_inv(v.norm(dim=-1)), 2.5 * v)  # any positive scale of the direction
    total, ln, ld = servo_loss(pred, v)
    assert total.item() < 1e-6 and ln.item() < 1e-6 and ld.item() < 1e-6


def test_loss_closed_forms():
    v = torch.tensor([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0]])
    pred = output(sigma_inv(v.norm(dim=-1)) + 0.3, -v)  # log-norm off by 0.3, direction opposite
    total, ln, ld = servo_loss(pred, v)
    assert abs(ln.item() - 0.3) < 1e-6 and abs(ld.item() - 2.0) < 1e-6 and abs(total.item() - 2.3) < 1e-6
    pred = output(torch.tensor([0.0]), torch.tensor([[1.0, 0, 0, 0, 0, 0]]))  # orthogonal
    assert abs(servo_loss(pred, v)[2].item() - 1.0) < 1e-6


def test_zero_label_has_finite_gradients():
    l = torch.zeros(2, requires_grad=True)
    d = torch.randn(2, 6, requires_grad=True)
    total, _, _ = servo_loss(output(l, d), torch.zeros(2, 6))
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(l.grad).all() and torch.isfinite(d.grad).all()
