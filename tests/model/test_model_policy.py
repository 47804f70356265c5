"""NeuralPolicy end to end on random images: a finite velocity through the Policy interface,
and each branch of the hybrid/PBVS switch reproduced from its documented steps."""

import cv2
import numpy as np
import pytest
import torch

import cnstrain.policy as policy_module
from cnsdata.control.policy import Observation, Policy
from cnsdata.errors import UserError
from cnsdata.geometry import Intrinsics, denormalize_velocity, hybrid_velocity, inverse_pbvs
from cnstrain.model import CNSNet, ModelConfig, save_model
from cnstrain.policy import NeuralPolicy

TINY = dict(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
            fine_width=8, controller_width=32, controller_depth=1)
K_REAL = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return CNSNet(ModelConfig(**TINY)).eval()


def observation(seed=0, d_star=0.8):
    rng = np.random.default_rng(seed)
    img = lambda: rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)  # noqa: E731
    return Observation(img(), img(), K_REAL, d_star)


def network_velocity(model, obs):
    t = lambda im: torch.from_numpy(cv2.resize(im, (64, 64), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None]  # noqa: E731
    with torch.no_grad():
        return model(t(obs.current_rgb), t(obs.desired_rgb)).velocity()[0].double().numpy()


def test_acts_through_the_policy_interface(model):
    pol = NeuralPolicy(model)
    assert isinstance(pol, Policy)
    obs = observation()
    pol.reset(obs)
    v = pol.act(obs)
    assert v.shape == (6,) and np.all(np.isfinite(v))
    np.testing.assert_allclose(pol.last.v_norm, network_velocity(model, obs), rtol=1e-5, atol=1e-7)


def test_arrive_holds_still_below_the_predicted_speed_and_only_there(model):
    obs = observation(seed=3)
    speed = float(np.linalg.norm(network_velocity(model, obs)))
    moving = NeuralPolicy(model, arrive=speed * 0.99).act(obs)
    np.testing.assert_allclose(moving, NeuralPolicy(model).act(obs), atol=1e-12)
    assert np.linalg.norm(moving) > 0
    assert np.array_equal(NeuralPolicy(model, arrive=speed * 1.01).act(obs), np.zeros(6))
    with pytest.raises(ValueError, match="arrive"):
        NeuralPolicy(model, arrive=-1.0)


@pytest.mark.parametrize("hybrid", [True, False])
def test_an_adaptive_gain_multiplies_the_command_by_its_closed_form(model, hybrid):
    """``adaptive_gain`` (gain at zero a, knee k): the command is the ungained one times
    1 + (a - 1) exp(-|v_norm| / k) of the network's own normalised speed, so a knee far above the
    speed gives nearly a, one far below gives the command as it was; gain at zero 1 is none, and
    the arrival threshold still reads the predicted speed, not the gained command. With a least
    confidence above the step's mean match confidence the command is as it was."""
    import math

    obs = observation(seed=4)
    plain = NeuralPolicy(model, hybrid=hybrid)
    v = plain.act(obs)
    speed = float(np.linalg.norm(plain.last.v_norm))
    assert speed > 0 and np.linalg.norm(v) > 0
    for a, k in ((3.0, 0.2), (5.0, speed), (2.0, speed * 1e-3), (4.0, speed * 1e3)):
        gained = NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(a, k)).act(obs)
        np.testing.assert_allclose(gained, v * (1.0 + (a - 1.0) * math.exp(-speed / k)), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(2.0, speed * 1e-3)).act(obs), v,
                               rtol=1e-12)
    np.testing.assert_allclose(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(4.0, speed * 1e3)).act(obs), 4 * v,
                               rtol=1e-3)
    conf = plain.last_confidence
    assert 0.0 < conf < 1.0
    np.testing.assert_allclose(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(3.0, 0.2, conf * 0.999)).act(obs),
                               v * (1.0 + 2.0 * math.exp(-speed / 0.2)), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(3.0, 0.2, conf * 1.001)).act(obs), v)
    assert NeuralPolicy(model, adaptive_gain=(3.0, 0.2)).adaptive_gain == (3.0, 0.2, 0.0)
    assert NeuralPolicy(model, adaptive_gain=(1.0, 0.5)).adaptive_gain is None
    np.testing.assert_array_equal(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(1.0, 0.5)).act(obs), v)
    assert np.array_equal(NeuralPolicy(model, hybrid=hybrid, adaptive_gain=(5.0, 1.0), arrive=speed * 1.01).act(obs),
                          np.zeros(6))
    for bad in ((0.5, 0.2), (3.0, 0.0), (3.0, -1.0), (3.0, float("inf")), (float("nan"), 0.2), (3.0,),
                (3.0, 0.2, 1.0), (3.0, 0.2, -0.1), (3.0, 0.2, 0.1, 0.1)):
        with pytest.raises(ValueError, match="adaptive gain"):
            NeuralPolicy(model, adaptive_gain=bad)


@pytest.mark.parametrize("switch", [True, False])
def test_hybrid_switch_branches(model, monkeypatch, switch):
    monkeypatch.setattr(policy_module, "use_hybrid", lambda *a: switch)
    pol = NeuralPolicy(model, focal_aware=True)
    obs = observation(seed=3)
    v = pol.act(obs)
    v_real = denormalize_velocity(pol.last.v_norm, K_REAL, obs.d_star, K_canonical=Intrinsics.canonical(64))
    np.testing.assert_allclose(pol.last.v_real, v_real, atol=1e-12)
    assert pol.last.hybrid is switch
    if switch:
        # gravity centres: patch units at 64 px -> model pixels (x16) -> real pixels -> K^-1
        px = np.stack([pol.last.xg_cur, pol.last.xg_des]) * 16 * np.array([320 / 64, 240 / 64])
        xn = K_REAL.normalized(px)
        expected = hybrid_velocity(inverse_pbvs(v_real), xn[0], xn[1], Z_des=obs.d_star)
        assert not np.allclose(expected, v_real)
    else:
        expected = v_real
    np.testing.assert_allclose(v, expected, atol=1e-12)


def test_pbvs_only_and_focal_unaware(model):
    obs = observation(seed=4)
    pol = NeuralPolicy(model, hybrid=False, focal_aware=False)
    v = pol.act(obs)
    assert not pol.last.hybrid
    expected = denormalize_velocity(pol.last.v_norm, K_REAL, obs.d_star, K_canonical=Intrinsics.canonical(64),
                                    focal_aware=False)
    np.testing.assert_allclose(v, expected, atol=1e-12)


def test_gravity_centres_use_the_confidence_weights(model):
    pol = NeuralPolicy(model)
    obs = observation(seed=5)
    pol.act(obs)
    xy = np.array([[x + 0.5, y + 0.5] for y in range(4) for x in range(4)])
    assert np.all((pol.last.xg_cur > xy.min(0)) & (pol.last.xg_cur < xy.max(0)))
    # The image centre (2, 2 patches) is the principal point of this K: normalised (0, 0).
    np.testing.assert_allclose(pol.patch_to_normalized(np.array([[2.0, 2.0]]), K_REAL), [[0.0, 0.0]], atol=1e-12)


def test_bf16_autocast_policy(model):
    v = NeuralPolicy(model, amp=True).act(observation(seed=6))
    assert v.shape == (6,) and np.all(np.isfinite(v))


def test_from_checkpoint(model, tmp_path):
    path = save_model(model, tmp_path / "model.safetensors")
    pol = NeuralPolicy.from_checkpoint(path, hybrid=False)
    obs = observation(seed=7)
    np.testing.assert_allclose(pol.act(obs), NeuralPolicy(model, hybrid=False).act(obs), atol=1e-12)
    from_dir = NeuralPolicy.from_checkpoint(tmp_path, hybrid=False)  # a checkpoint directory
    np.testing.assert_allclose(from_dir.act(obs), pol.act(obs), atol=1e-12)
    with pytest.raises(UserError, match="no such model file"):
        NeuralPolicy.from_checkpoint(tmp_path / "missing.safetensors")


def test_truth_matches_model_reads_the_batch_matches_only():
    """matches_from = "truth": S is the ground truth's bilinear spread, the images' content
    does not enter S, and the closed-loop policy builds the matches from depth and poses."""
    from cnsdata.geometry import look_at
    from cnstrain.model.matching import bilinear_targets

    torch.manual_seed(0)
    net = CNSNet(ModelConfig(**TINY, matches_from="truth")).eval()
    g = torch.Generator().manual_seed(1)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=g)
    xy = torch.rand(2, 16, 2, generator=g) * 4
    xy[0, 3] = float("nan")
    with torch.no_grad():
        out = net(cur, cur, xy)
        q, seen = bilinear_targets(xy, (4, 4))
        torch.testing.assert_close(out.scores, q * seen.unsqueeze(-1))
        assert out.confidence[0, 3] == 0 and out.confidence[0, 2] == 1 and out.log_scores is None
        with pytest.raises(ValueError, match="match_xy"):
            net(cur, cur)
    pol = NeuralPolicy(net)
    assert pol.needs_depth
    K = Intrinsics.canonical(64)
    T = look_at(np.array([0.1, -0.1, 0.7]), np.zeros(3))
    depth = np.full((64, 64), 0.7, dtype=np.float32)
    img = np.zeros((64, 64, 3), np.uint8)
    obs = Observation(img, img, K, 0.7, T, T)
    obs.current_depth = obs.desired_depth = depth
    v = pol.act(obs)
    assert np.all(np.isfinite(v))
    # Identical poses: every patch lands on its own centre.
    m = pol._true_matches(obs)[0].numpy()
    centres = np.array([[w + 0.5, h + 0.5] for h in range(4) for w in range(4)])
    np.testing.assert_allclose(m, centres, atol=1e-4)
    with pytest.raises(ValueError, match="depth"):
        pol.act(Observation(img, img, K, 0.7, T, T))


def test_teacher_forcing_mixes_the_true_matches_into_s():
    from cnstrain.model.matching import true_score_matrix

    torch.manual_seed(0)
    net = CNSNet(ModelConfig(**TINY)).eval()
    g = torch.Generator().manual_seed(2)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=g)
    des = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=g)
    xy = torch.rand(2, 16, 2, generator=g) * 4
    xy[1, 5] = float("nan")
    with torch.no_grad():
        learned = net(cur, des)
        full = net(cur, des, xy, teacher=1.0)
        half = net(cur, des, xy, teacher=0.5)
    S_true, seen = true_score_matrix(xy, (4, 4))
    torch.testing.assert_close(full.scores[seen > 0], S_true[seen > 0])
    torch.testing.assert_close(full.scores[1, 5], learned.scores[1, 5])  # unseen row: the learned one
    torch.testing.assert_close(half.scores[0], 0.5 * S_true[0] + 0.5 * learned.scores[0])
    torch.testing.assert_close(full.log_scores, learned.log_scores)  # the matching loss trains the learned S
    assert not torch.allclose(full.log_norm, learned.log_norm)


def test_gravity_centres_of_a_refined_policy_are_those_of_its_matches_whatever_their_weights():
    """With refined matches the desired gravity centre is the confidence-weighted mean of the
    matches the controller read, not of S times the visibility weights (rows that do not sum to
    1 would pull it towards the origin and switch the hybrid law on at the goal)."""
    torch.manual_seed(0)
    model = CNSNet(ModelConfig(**TINY, refine=True, refine_width=8, refine_crop=16, controller_head="error")).eval()
    torch.nn.init.constant_(model.visibility.bias, -4.0)  # weights about 0.02
    obs = observation(seed=5)
    pol = NeuralPolicy(model)
    pol.act(obs)
    t = lambda im: torch.from_numpy(cv2.resize(im, (64, 64), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None]  # noqa: E731
    with torch.no_grad():
        out = model(t(obs.current_rgb), t(obs.desired_rgb))
    conf = out.confidence[0].double().numpy()
    w = conf / conf.sum()
    # the bilinear spread keeps a point between the outer patch centres; beyond them it clamps
    matched = out.refined_xy[0].double().numpy().clip(0.5, 3.5)
    np.testing.assert_allclose(pol.last.xg_des, w @ matched, atol=1e-5)
    assert float(torch.sigmoid(out.visibility_logit).max()) < 0.05
    assert np.linalg.norm(pol.last.xg_des) > 1.0  # what the weighted rows gave: about 0.02 x the centre


@pytest.mark.parametrize("settings", [{}, {"refine_lk": True}, {"refine_lk": True, "refine_plane": True}])
def test_read_rows_are_the_bilinear_rows_of_the_matches_read(settings):
    """ServoOutput.read_rows, which the policy's gravity centres read: the perfect matcher's S at
    the matches the controller read (refined or polished), bit for bit what true_score_matrix
    gives for them, and ``scores`` is it times the weights."""
    from cnstrain.model.matching import true_score_matrix

    torch.manual_seed(1)
    model = CNSNet(ModelConfig(**TINY, refine=True, refine_width=8, refine_crop=16, controller_head="error",
                               **settings)).eval()
    gen = torch.Generator().manual_seed(2)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=gen)
    des = torch.roll(cur, (3, -2), dims=(-2, -1))
    with torch.no_grad():
        out = model(cur, des)
    expected, _ = true_score_matrix(out.read_xy.float(), out.grid)
    assert torch.equal(out.read_rows, expected)
    weights = torch.sigmoid(out.visibility_logit)
    assert torch.equal(out.scores, expected * weights.unsqueeze(-1))
