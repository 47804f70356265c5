"""The matching loss and match accuracy on tiny cases whose answers are known in closed form."""

import math

import torch

from cnstrain.losses import match_accuracy, match_targets, matching_loss
from cnstrain.model import ServoOutput
from cnstrain.model.matching import score_matrix

NAN = float("nan")


def output(logits, grid):
    S = torch.softmax(logits, dim=-1)
    B, N = S.shape[:2]
    return ServoOutput(torch.zeros(B), torch.zeros(B, 6), S, torch.zeros(B, N), grid, torch.log_softmax(logits, dim=-1))


def test_loss_and_gradient_on_a_two_patch_case():
    # Grid 1 x 2: patch 0 truly lands in desired patch 1 (x = 1.5), patch 1 is not seen.
    logits = torch.tensor([[[math.log(0.8), math.log(0.2)], [0.0, 0.0]]], requires_grad=True)
    xy = torch.tensor([[[1.5, 0.5], [NAN, NAN]]])
    loss = matching_loss(output(logits, (1, 2)), xy)
    assert loss.item() == torch.tensor(-math.log(0.2)).item()
    loss.backward()
    # d(-log softmax_t)/d logits = softmax - onehot(t), for the one seen row; zero elsewhere.
    torch.testing.assert_close(logits.grad, torch.tensor([[[0.8, -0.8], [0.0, 0.0]]]))


def test_mean_over_seen_patches_only_and_nothing_seen():
    logits = torch.zeros(2, 4, 4)
    xy = torch.full((2, 4, 2), NAN)
    xy[0, 0] = torch.tensor([0.2, 0.2])
    xy[1, 3] = torch.tensor([1.9, 1.9])
    assert matching_loss(output(logits, (2, 2)), xy).item() == torch.tensor(math.log(4.0)).item()
    none = torch.full((2, 4, 2), NAN)
    z = torch.zeros(2, 4, 4, requires_grad=True)
    loss = matching_loss(output(z, (2, 2)), none)
    loss.backward()
    assert loss.item() == 0.0 and torch.all(z.grad == 0)


def test_targets_follow_patch_cells():
    xy = torch.tensor([[[0.0, 0.0], [2.999, 0.5], [0.5, 1.0], [NAN, NAN]]])
    target, seen = match_targets(xy, (2, 3))
    assert target.tolist() == [[0, 2, 3, 0]] and seen.tolist() == [[True, True, True, False]]


def test_match_accuracy_counts_within_one_patch():
    # 1 x 4 grid; rows of S peak at desired patches 0, 1, 3, 2.
    logits = torch.full((1, 4, 4), -10.0)
    for i, k in enumerate([0, 1, 3, 2]):
        logits[0, i, k] = 10.0
    xy = torch.tensor([[[0.5, 0.5], [2.4, 0.5], [1.2, 0.5], [NAN, NAN]]])
    # patch 0: centre 0.5 vs 0.5 (hit); patch 1: 1.5 vs 2.4 (0.9, hit); patch 2: 3.5 vs 1.2 (miss)
    acc, n = match_accuracy(output(logits, (1, 4)), xy)
    assert n == 3 and acc == 2 / 3


def test_score_matrix_log_is_the_log_of_s_and_finite_where_s_underflows():
    f_cur = torch.tensor([[[30.0, 0.0], [0.0, 1.0]]])
    f_des = torch.tensor([[[30.0, 0.0], [-30.0, 0.0]]])
    S, conf, log_S = score_matrix(f_cur, f_des, 0.01, return_log=True)
    assert S[0, 0, 1] == 0.0 and torch.isfinite(log_S).all()
    torch.testing.assert_close(log_S.exp(), S)
    S2, conf2 = score_matrix(f_cur, f_des, 0.01)
    torch.testing.assert_close(S2, S) and torch.testing.assert_close(conf2, conf)


def test_bilinear_targets_keep_the_landing_point_as_their_mean():
    from cnstrain.losses import bilinear_targets

    grid = (3, 4)
    xy = torch.tensor([[[1.3, 2.2], [0.5, 0.5], [0.1, 2.9], [NAN, NAN]]])
    q, seen = bilinear_targets(xy, grid)
    assert seen.tolist() == [[True, True, True, False]]
    torch.testing.assert_close(q[0, :3].sum(-1), torch.ones(3))
    centres = torch.tensor([[w + 0.5, h + 0.5] for h in range(3) for w in range(4)])
    torch.testing.assert_close(q[0, 0] @ centres, xy[0, 0])  # interior: exact mean
    assert q[0, 1, 0] == 1.0  # on a centre: all mass there
    torch.testing.assert_close(q[0, 2] @ centres, torch.tensor([0.5, 2.5]))  # beyond the corner centre: clamped
    # The loss is the cross-entropy against q: at S = q it equals q's entropy, its minimum.
    logits = torch.log(q[:, :3].clamp_min(1e-12))
    out = output(logits, grid)
    best = matching_loss(out, xy[:, :3], "bilinear")
    entropy = -(q[0, :3] * torch.log(q[0, :3].clamp_min(1e-12))).sum(-1).mean()
    assert abs(best.item() - entropy.item()) < 1e-5
    worse = matching_loss(output(logits + torch.randn(logits.shape, generator=torch.Generator().manual_seed(0)), grid),
                          xy[:, :3], "bilinear")
    assert worse.item() > best.item()
