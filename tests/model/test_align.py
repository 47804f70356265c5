"""model.align_passes (cnstrain.model.align): the maps of quarter turns are the exact pixel
rotations, RANSAC recovers known maps through outliers, the truth is carried into the aligned
frame and back consistently, and the aligned network is equivariant to turns of the desired
image."""

import numpy as np
import pytest
import torch

from cnstrain.losses import aligned_truth, in_window, matching_loss
from cnstrain.model import CNSNet, ModelConfig
from cnstrain.model.align import map_points, robust_map, turn_map, warp_to_current
from cnstrain.model.refine import argmax_centres
from cnstrain.model.rope import patch_positions


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_the_map_of_a_quarter_turn_warps_to_the_exact_pixel_rotation(k):
    img = torch.rand(2, 3, 32, 32)
    H = turn_map(k, (4, 4)).expand(2, 3, 3)
    assert torch.equal(warp_to_current(img, H, (4, 4)), torch.rot90(img, k, dims=(-2, -1)))
    # and points: what the turned image shows at p is the desired image's H p
    p = patch_positions(4, 4)[None]
    q = map_points(H[:1], p)[0]
    turned = torch.rot90(torch.arange(16.0).view(4, 4), k)  # desired patch index at each turned patch
    own = (q[:, 1] - 0.5) * 4 + (q[:, 0] - 0.5)
    assert torch.allclose(own, turned.flatten())


def test_warp_follows_a_general_map_and_leaves_zeros_outside():
    """A(p) = img(H p) for a translation by whole pixels: the shifted image, zeros where it left."""
    img = torch.rand(1, 3, 16, 16) + 1.0
    H = torch.tensor([[[1.0, 0.0, 0.25], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]]])  # +1 and -2 px (4 px a patch)
    out = warp_to_current(img, H, (4, 4))  # out[r, c] = img[r - 2, c + 1]
    assert torch.allclose(out[..., 2:, :15], img[..., :14, 1:], atol=1e-6)
    assert torch.equal(out[..., :2, :], torch.zeros_like(out[..., :2, :]))
    assert torch.equal(out[..., 15], torch.zeros_like(out[..., 15]))


@pytest.mark.parametrize("kind", ["similarity", "homography"])
def test_robust_map_recovers_a_known_map_through_sixty_percent_outliers(kind):
    rng = np.random.default_rng(0)
    src = patch_positions(8, 8).double().numpy()
    a = np.radians(130.0)
    H = np.array([[1.2 * np.cos(a), -1.2 * np.sin(a), 5.0], [1.2 * np.sin(a), 1.2 * np.cos(a), 3.0], [0.0, 0.0, 1.0]])
    if kind == "homography":
        H[2, :2] = [0.02, -0.015]
    q = np.c_[src, np.ones(64)] @ H.T
    dst = q[:, :2] / q[:, 2:]
    bad = rng.permutation(64)[:38]
    dst[bad] = rng.uniform(0, 8, (38, 2))
    dst[bad[:3]] = np.nan
    got, inliers = robust_map(src, dst, kind, 0.5)
    assert inliers >= 26
    q = np.c_[src, np.ones(64)] @ got.T
    assert np.abs(q[:, :2] / q[:, 2:] - np.c_[src, np.ones(64)] @ H.T[:, :2] / (np.c_[src, np.ones(64)] @ H.T[:, 2:])).max() < 1e-3
    assert robust_map(src[:2], dst[:2], kind, 0.5) == (None, 0)
    with pytest.raises(ValueError, match="unknown alignment kind"):
        robust_map(src, dst, "affine", 0.5)


def small(**kw):
    return ModelConfig(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
                       fine_width=8, controller_width=32, controller_depth=1, refine=True, refine_width=8,
                       refine_crop=16, controller_head="error", **kw)


def test_the_truth_in_the_aligned_frame_is_the_current_patch_grid_when_the_turn_undoes_the_pair():
    """desired = current turned by a quarter turn: the true match of each current patch is its
    turned position; mapped by the inverse of the turn that undoes it, it is the patch itself."""
    from cnstrain.model.network import ServoOutput

    grid = (4, 4)
    p = patch_positions(*grid)
    # desired = rot90(current, 1): current point x shows at H^-1 x, H the one-turn map
    truth = map_points(torch.linalg.inv(turn_map(1, grid)).float()[None], p[None])
    # the aligned image is desired(H p) = rot90(desired, 3) = current: the truth is the grid itself
    out = ServoOutput(torch.zeros(1), torch.zeros(1, 6), torch.zeros(1, 16, 16), torch.zeros(1, 16), grid,
                      align_map=turn_map(3, grid).float()[None])
    assert torch.allclose(aligned_truth(out, truth)[0], p, atol=1e-5)
    # a point mapped outside the aligned image is not seen there
    far = truth.clone()
    far[0, 0] = torch.tensor([-3.0, 1.0])
    assert torch.isnan(aligned_truth(out, far)[0, 0]).all()


def test_aligned_turn_selection_keeps_the_turn_whose_alignment_matches_best():
    """turn_select = "aligned": each of the four turns is aligned and matched again, and the one
    with the highest mean confidence after that wins; the same as starting from each turn in
    turn (forward(turns=k): one alignment pass from that turn) and keeping the most confident."""
    torch.manual_seed(3)
    net = CNSNet(small(rotation_search=True, turn_margin=0.0, align_passes=1, turn_select="aligned")).eval()
    cur = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    des = torch.rot90(cur, 1, dims=(-2, -1))  # the turn that undoes it aligns the image with itself
    with torch.no_grad():
        got = net(cur, des)
        each = [net(cur, des, turns=torch.tensor([k])) for k in range(4)]
    best = int(np.argmax([float(o.confidence.mean()) for o in each]))
    assert best == 3
    assert torch.allclose(got.log_scores, each[best].log_scores, atol=1e-4)
    assert torch.allclose(got.align_map, each[best].align_map, atol=1e-4)
    # without gradient the search's own pass is the final matching (two matcher calls: the four
    # turns, then the four aligned); with gradient the chosen pair is matched once more, live
    calls = []
    forward = net.matcher.forward
    net.matcher.forward = lambda *a, **k: calls.append(a[0].shape[0]) or forward(*a, **k)
    with torch.no_grad():
        net(cur, des)
    assert calls == [4, 4]
    calls.clear()
    live = net(cur, des)
    assert calls == [4, 4, 1] and live.log_scores.requires_grad
    torch.testing.assert_close(live.log_scores.detach(), got.log_scores, atol=1e-5, rtol=0)


def test_aligned_network_is_equivariant_to_quarter_turns_of_the_desired_image_and_consistent():
    """With the search (margin 0) and an alignment pass the network sees the same candidates
    whether or not the desired image was turned first: the same aligned S (in the current
    frame), refined matches mapped by the turn; coarse_xy is the argmax mapped by align_map, and
    the matching loss is the cross-entropy of the aligned S against the truth carried into the
    aligned frame."""
    torch.manual_seed(0)
    net = CNSNet(small(rotation_search=True, turn_margin=0.0, align_passes=1)).eval()
    torch.nn.init.normal_(net.refiner.net[-1].weight, std=0.1)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    des = torch.roll(cur, shifts=(5, -3), dims=(-2, -1))
    turned = torch.rot90(des, 1, dims=(-2, -1))  # (x, y) -> (y, 4 - x) in patch units
    with torch.no_grad():
        a, b = net(cur, des), net(cur, turned)
    assert a.align_map is not None and a.coarse_xy is not None
    assert torch.allclose(a.log_scores, b.log_scores, atol=1e-4)
    want = torch.stack([a.refined_xy[..., 1], 4 - a.refined_xy[..., 0]], dim=-1)
    assert torch.allclose(b.refined_xy, want, atol=1e-3)
    assert torch.allclose(a.coarse_xy, map_points(a.align_map, argmax_centres(a.log_scores, a.grid)), atol=1e-6)
    # the loss in the aligned frame, computed by hand
    truth = patch_positions(4, 4).expand(2, -1, -1) + 0.3
    inv = torch.linalg.inv(a.align_map.double())
    t = map_points(inv, truth)
    cell = (t[..., 1].floor().clamp(0, 3) * 4 + t[..., 0].floor().clamp(0, 3)).long()
    inside = ((t >= 0) & (t <= 4)).all(-1)
    ce = -a.log_scores.gather(-1, cell.unsqueeze(-1)).squeeze(-1)
    assert float(matching_loss(a, truth)) == pytest.approx(float(ce[inside].mean()), abs=1e-5)
    assert torch.equal(in_window(a, truth), ((a.coarse_xy - truth).abs() <= 1.0).all(-1))


def test_turn_of_a_map_is_the_nearest_quarter_turn():
    from cnstrain.model.align import turn_of

    for k in range(4):
        assert int(turn_of(turn_map(k, (8, 8))[None], (8, 8))[0]) == k
    a = np.radians(100.0)  # a similarity turned by 100 deg and zoomed, then made projective: one turn
    H = torch.tensor([[[1.3 * np.cos(a), -1.3 * np.sin(a), 2.0], [1.3 * np.sin(a), 1.3 * np.cos(a), 1.0],
                       [0.01, -0.02, 1.0]]])
    assert int(turn_of(H, (8, 8))[0]) == 1 and int(turn_of(torch.linalg.inv(H), (8, 8))[0]) == 3
    a = np.radians(55.0)  # within the hysteresis no turn, beyond it the nearest
    R55 = torch.tensor([[[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]])
    assert int(turn_of(R55, (8, 8))[0]) == 1 and int(turn_of(R55, (8, 8), hysteresis_deg=60.0)[0]) == 0


def test_unturn_velocity_is_the_pbvs_of_the_rolled_back_pose():
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import make_pose, pbvs_velocity
    from cnstrain.model.align import unturn_velocity

    rng = np.random.default_rng(5)
    for k in range(4):
        T_world_des = make_pose(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
        T_world_cur = make_pose(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
        rolled = T_world_des @ make_pose(Rotation.from_euler("z", 90.0 * k, degrees=True).as_matrix(), np.zeros(3))
        towards_rolled = pbvs_velocity(np.linalg.inv(rolled) @ T_world_cur)
        np.testing.assert_allclose(unturn_velocity(towards_rolled, k), pbvs_velocity(np.linalg.inv(T_world_des) @ T_world_cur),
                                   atol=1e-9)


def test_given_turns_replace_the_search_and_config_refusals():
    torch.manual_seed(0)
    net = CNSNet(small(rotation_search=True, align_passes=1)).eval()
    cur = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    des = torch.rot90(cur, 2, dims=(-2, -1))
    with torch.no_grad():
        # from the turn that undoes the pair the first matching is of the current image with itself,
        # as it is without a turn on the pair (current, current): the same aligned images after
        a = net(cur, des, turns=torch.tensor([2]))
        b = net(cur, cur, turns=torch.tensor([0]))
    assert torch.allclose(a.log_scores, b.log_scores, atol=1e-4)
    assert torch.allclose(a.align_map.double(), turn_map(2, (4, 4)) @ b.align_map[0].double(), atol=1e-3)
    with pytest.raises(ValueError, match="align_passes needs refine"):
        ModelConfig(align_passes=1)
    with pytest.raises(ValueError, match="align_passes must be an integer"):
        small(align_passes=-1)
    with pytest.raises(ValueError, match="turn_margin"):
        small(turn_margin=-0.1)
    with pytest.raises(ValueError, match="align_threshold"):
        small(align_passes=1, align_threshold=0)


@pytest.mark.usefixtures("shared_cache")
def test_the_turn_from_a_label_is_the_pixel_rotation_a_rendered_roll_gives():
    """A camera rolled about its optical axis by j quarter turns renders the desired image
    rotated by a quarter-turn permutation; the turn that the pair's label gives
    (turns_from_labels, from the normalised PBVS label alone) is the one whose rot90 of the
    desired image is the current image, and its soft target peaks there."""
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import Intrinsics, look_at, make_pose, normalized_label, relative_pose
    from cnsdata.sim.render import Renderer
    from cnsdata.sim.scene import SceneConfig, assemble_scene
    from cnstrain.model.align import turn_targets, turns_from_labels

    spec = assemble_scene(np.random.default_rng(21), "pybullet_data", SceneConfig(min_objects=3), 1.0, "train", "r")
    K = Intrinsics.canonical(64)
    T_des = look_at(np.array([0.1, -0.2, 0.9]), np.zeros(3))
    with Renderer(64, 64) as r:
        r.load_scene(spec)
        des = torch.from_numpy(r.render(T_des, K).rgb.copy()).permute(2, 0, 1)
        for j, extra in ((1, 0.0), (2, 10.0), (3, -20.0)):
            roll = make_pose(Rotation.from_euler("z", 90.0 * j + extra, degrees=True).as_matrix(), np.zeros(3))
            T_cur = T_des @ roll
            cur = torch.from_numpy(r.render(T_cur, K).rgb.copy()).permute(2, 0, 1)
            label = torch.from_numpy(normalized_label(relative_pose(T_des, T_cur), 1.0))[None]
            k = int(turns_from_labels(label)[0])
            assert int(turn_targets(label)[0].argmax()) == k
            err = [float((torch.rot90(des, m, dims=(-2, -1)).float() - cur.float()).abs().mean()) for m in range(4)]
            assert int(np.argmin(err)) == k, err
            if extra == 0.0:
                assert err[k] < 1.0  # an exact permutation, up to the rasteriser's edges


def test_the_turn_head_scores_the_four_turns_and_learns_while_given_turns_are_followed():
    from cnstrain.losses import turn_loss
    from cnstrain.model.align import turn_targets

    torch.manual_seed(1)
    net = CNSNet(small(rotation_search=True, align_passes=1, turn_head=True))
    cur = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    des = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    net.eval()
    with torch.no_grad():
        out = net(cur, des)
    assert out.turn_logits.shape == (3, 4)
    chosen = out.turn_logits.argmax(dim=1)
    net.train()
    label = torch.tensor([[0.1, 0.0, 0.0, 0.0, 0.0, -1.5], [0.0, 0.1, 0.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]])
    given = (chosen + 1) % 4
    out = net(cur, des, turns=given)
    loss = turn_loss(out, label)
    want = -(turn_targets(label) * torch.log_softmax(out.turn_logits, dim=-1)).sum(-1).mean()
    assert float(loss.detach()) == pytest.approx(float(want.detach()), rel=1e-6)
    loss.backward()
    assert net.turn_head.mlp[0].weight.grad is not None and net.turn_head.scale.grad.abs() > 0
    with pytest.raises(ValueError, match="turn_head needs"):
        small(turn_head=True)
    with pytest.raises(ValueError, match="turn_select"):
        small(turn_select="inliers")


def rendered_turned_pair(cur_at):
    """A rendered pair (128 px, canonical K): the desired camera above the scene, the current
    one at ``cur_at`` looking at the origin and rolled by 100 deg -> (cur, des, K, T_cur, T_des)."""
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import Intrinsics, look_at, make_pose
    from cnsdata.sim.render import Renderer
    from cnsdata.sim.scene import SceneConfig, assemble_scene

    spec = assemble_scene(np.random.default_rng(21), "pybullet_data", SceneConfig(min_objects=3), 1.0, "train", "r")
    K = Intrinsics.canonical(128)
    T_des = look_at(np.array([0.05, -0.1, 0.8]), np.zeros(3))
    T_cur = look_at(np.asarray(cur_at, float), np.zeros(3)) @ make_pose(
        Rotation.from_euler("z", 100.0, degrees=True).as_matrix(), np.zeros(3))
    with Renderer(128, 128) as r:
        r.load_scene(spec)
        des, cur = r.render(T_des, K).rgb.copy(), r.render(T_cur, K).rgb.copy()
    return cur, des, K, T_cur, T_des


@pytest.mark.usefixtures("shared_cache")
def test_the_policy_takes_quarter_turns_of_the_desired_view_out_exactly():
    """A desired camera rolled by a quarter turn sees its image turned (rot90); the aligning
    policy finds the turn and turns the image back before the network, so the network sees the
    same pair, and the velocity it returns is the one towards the rolled camera: the PBVS of the
    same estimated pose seen from the rolled frame."""
    from pathlib import Path

    from scipy.spatial.transform import Rotation

    from cnsdata.control.policy import Observation
    from cnsdata.geometry import inverse_pbvs, make_pose, pbvs_velocity
    from cnstrain.export import with_model_settings
    from cnstrain.model import load_model
    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-near-error-short-plane" / "model.safetensors"
    model = with_model_settings(load_model(weights), ["rotation_search=true", "turn_margin=0.0", "align_passes=1",
                                                      "refine_plane=false"], weights)
    cur, des, K, T_cur, T_des = rendered_turned_pair([-0.2, 0.15, 0.75])
    velocities, turns = [], []
    for j in range(2):
        policy = NeuralPolicy(model, hybrid=False)
        obs = Observation(cur, np.ascontiguousarray(np.rot90(des, j)), K, 0.8, T_cur, T_des)  # desired camera rolled by 90 j deg
        policy.reset(obs)
        velocities.append(policy.act(obs))
        turns.append(int(policy._turns[0]))
    assert turns[0] != 0 and (turns[0] - turns[1]) % 4 == 1  # the turn was found, and follows the roll
    roll = make_pose(Rotation.from_euler("z", 90.0, degrees=True).as_matrix(), np.zeros(3))
    want = pbvs_velocity(np.linalg.inv(roll) @ inverse_pbvs(velocities[0]))
    np.testing.assert_allclose(velocities[1], want, atol=1e-6)


@pytest.mark.usefixtures("shared_cache")
def test_an_unsure_policy_holds_still_once_its_confidence_has_stayed_low():
    """``unsure_confidence`` / ``unsure_steps``: with the threshold just above the mean match
    confidence the pair gives, the policy returns what the ungated one returns for
    ``unsure_steps - 1`` steps, zero with ``last_failed`` on the next (the network ran) and on
    every step after it without running the network; reset() starts afresh. With the threshold
    just below, it is the ungated policy step for step. The loop's Kalman smoothing commands
    zero on such a step instead of its extrapolation."""
    from pathlib import Path

    from cnsdata.control.policy import Observation
    from cnstrain.evaluate.smoothing import KalmanSmoothed
    from cnstrain.model import load_model
    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
    model = load_model(weights)
    cur, des, K, T_cur, T_des = rendered_turned_pair([-0.15, 0.1, 0.78])
    confidences = []
    forward = model.forward

    def recorded(*a, **k):
        out = forward(*a, **k)
        confidences.append(float(out.confidence[0].double().mean()))
        return out

    model.forward = recorded

    def run(policy, steps=5):
        obs = Observation(cur, des, K, 0.8, T_cur, T_des)
        policy.reset(obs)
        out = []
        for _ in range(steps):
            n = len(confidences)
            v = policy.act(obs)
            out.append((v, policy.last_failed, len(confidences) - n))
        return out

    ungated = run(NeuralPolicy(model, hybrid=False, search_every=1))
    assert not any(f for _, f, _ in ungated)
    c = confidences[:]
    low, high = min(c), max(c)
    assert 0.0 < low <= high < 1.0
    free = run(NeuralPolicy(model, hybrid=False, search_every=1, unsure_confidence=low * 0.999, unsure_steps=3))
    for (v, failed, _), (w, _, _) in zip(free, ungated):
        assert not failed
        np.testing.assert_array_equal(v, w)
    gated = NeuralPolicy(model, hybrid=False, search_every=1, unsure_confidence=min(high * 1.001, 0.999), unsure_steps=3)
    steps = run(gated)
    for (v, failed, n), (w, _, _) in zip(steps[:2], ungated):
        assert not failed and n > 0
        np.testing.assert_array_equal(v, w)
    assert steps[2][1] and steps[2][2] > 0 and not steps[2][0].any()  # the third doubtful step: ran, zero out
    assert all(f and n == 0 and not v.any() for v, f, n in steps[3:])  # after it: nothing computed
    assert gated.unsure
    gated.reset(None)
    assert not gated.unsure and not gated.last_failed
    late = run(NeuralPolicy(model, hybrid=False, search_every=1, unsure_confidence=min(high * 1.001, 0.999),
                            unsure_steps=2, unsure_after=2))  # steps 2 and 3 are counted: zero from step 3 on
    assert [f for _, f, _ in late] == [False, False, False, True, True]
    for (v, _, _), (w, _, _) in zip(late[:3], ungated):
        np.testing.assert_array_equal(v, w)

    smoothed = KalmanSmoothed(NeuralPolicy(model, hybrid=False, search_every=1,
                                           unsure_confidence=min(high * 1.001, 0.999), unsure_steps=3))
    out = run(smoothed)
    assert [f for _, f, _ in out] == [False, False, True, True, True]
    assert out[1][0].any() and not any(v.any() for v, _, _ in out[2:])


@pytest.mark.usefixtures("shared_cache")
def test_a_tracking_policy_matches_once_a_step_and_keeps_its_maps_in_the_turned_frame():
    """model.track_align / track_plane: after the first step (the quarter-turn search) every step
    runs one coarse matching, from the similarity fitted to the previous step's matches, and the
    plane polish starts from the previous homography; the maps live in the frame of the tracked
    turn, so over several steps the policy stays exactly equivariant to a quarter-turn roll of
    the desired camera, and reset() forgets them."""
    from pathlib import Path

    from scipy.spatial.transform import Rotation

    from cnsdata.control.policy import Observation
    from cnsdata.geometry import inverse_pbvs, make_pose, pbvs_velocity
    from cnstrain.export import with_model_settings
    from cnstrain.model import load_model
    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
    settings = ["refine_lk=true", "refine_plane=true", "turn_select=aligned"]
    cur, des, K, T_cur, T_des = rendered_turned_pair([-0.15, 0.1, 0.78])
    roll = make_pose(Rotation.from_euler("z", 90.0, degrees=True).as_matrix(), np.zeros(3))

    def run(extra, j, steps=4):
        model = with_model_settings(load_model(weights), settings + extra, weights)
        calls = []
        forward = model.matcher.forward
        model.matcher.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)
        policy = NeuralPolicy(model, hybrid=False)
        obs = Observation(cur, np.ascontiguousarray(np.rot90(des, j)), K, 0.8, T_cur, T_des)
        policy.reset(obs)
        per_step, vs = [], []
        for _ in range(steps):
            n = len(calls)
            vs.append(policy.act(obs))
            per_step.append(len(calls) - n)
        return vs, per_step, policy

    tracked = ["track_align=true", "track_plane=true"]
    v0, calls0, p0 = run(tracked, 0)
    v1, calls1, _ = run(tracked, 1)
    _, plain_calls, _ = run([], 0)
    assert calls0[1:] == [1, 1, 1] and plain_calls[1:] == [2, 2, 2]
    # track_within: a pair whose alignment moves the image more than that starts afresh each step
    _, far_calls, _ = run(tracked + ["track_within=0.001"], 0)
    assert far_calls[1:] == [2, 2, 2]
    assert p0._start is not None and p0._plane is not None
    for a, b in zip(v0, v1):
        np.testing.assert_allclose(b, pbvs_velocity(np.linalg.inv(roll) @ inverse_pbvs(a)), atol=1e-6)
    p0.reset(None)
    assert p0._start is None and p0._plane is None and p0._turns is None
    with pytest.raises(ValueError, match="track_align needs align_passes"):
        small(track_align=True)
    with pytest.raises(ValueError, match="track_plane needs refine_plane"):
        small(track_plane=True)
    with pytest.raises(ValueError, match="track_within"):
        small(track_within=-1.0)


def test_corner_shift_is_the_largest_corner_displacement():
    from cnstrain.model.align import corner_shift

    shift = torch.eye(3, dtype=torch.float64).repeat(3, 1, 1)
    shift[1, :2, 2] = torch.tensor([0.3, -0.7])  # a translation: every corner moves by it
    shift[2] = turn_map(1, (4, 4))  # a quarter turn about the centre: corners move by the side
    got = corner_shift(shift, (4, 4))
    assert torch.allclose(got, torch.tensor([0.0, 0.7, 4.0]), atol=1e-6)
    at_infinity = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]])  # corner (0, 0) to infinity
    assert torch.isinf(corner_shift(at_infinity, (4, 4))).all()


@pytest.mark.usefixtures("shared_cache")
def test_a_batch_with_its_desired_cameras_rolled_is_the_rendered_rolled_pair():
    """turn_desired against the renderer and the ground-truth matches of the rolled desired
    camera: the turned image is the rolled camera's render, the label the PBVS towards it, the
    matches the reprojection into it."""
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import Intrinsics, look_at, make_pose, normalized_label, relative_pose
    from cnsdata.geometry.correspondence import coarse_matches
    from cnsdata.sim.render import Renderer
    from cnsdata.sim.scene import SceneConfig, assemble_scene
    from cnstrain.model.align import turn_desired

    spec = assemble_scene(np.random.default_rng(21), "pybullet_data", SceneConfig(min_objects=3), 1.0, "train", "r")
    K = Intrinsics.canonical(64)
    T_des = look_at(np.array([0.1, -0.2, 0.9]), np.zeros(3))
    T_cur = look_at(np.array([-0.15, 0.1, 0.85]), np.zeros(3))
    grid = (4, 4)
    with Renderer(64, 64) as r:
        r.load_scene(spec)
        des = r.render(T_des, K, depth=True)
        cur = r.render(T_cur, K, depth=True)
        batch = {"current": torch.from_numpy(cur.rgb.copy()).permute(2, 0, 1)[None],
                 "desired": torch.from_numpy(des.rgb.copy()).permute(2, 0, 1)[None],
                 "label": torch.from_numpy(normalized_label(relative_pose(T_des, T_cur), 1.0)).float()[None],
                 "match_xy": torch.from_numpy(coarse_matches(cur.depth, des.depth, K, K, relative_pose(T_des, T_cur), grid)[0])[None]}
        for k in (1, 2, 3):
            T_rolled = T_des @ make_pose(Rotation.from_euler("z", 90.0 * k, degrees=True).as_matrix(), np.zeros(3))
            rolled = r.render(T_rolled, K, depth=True)
            got = turn_desired(batch, torch.tensor([k]), grid)
            assert float((got["desired"][0].float() - torch.from_numpy(rolled.rgb.copy()).permute(2, 0, 1).float()).abs().mean()) < 1.0
            want = normalized_label(relative_pose(T_rolled, T_cur), 1.0)
            np.testing.assert_allclose(got["label"][0].numpy(), want, atol=1e-5)
            truth = coarse_matches(cur.depth, rolled.depth, K, K, relative_pose(T_rolled, T_cur), grid)[0]
            seen = np.isfinite(truth).all(-1) & np.isfinite(got["match_xy"][0].numpy()).all(-1)
            assert seen.sum() >= 8
            err = np.abs(got["match_xy"][0].numpy()[seen] - truth[seen]).max(axis=1)
            assert np.median(err) < 0.01 and (err < 0.05).mean() >= 0.9  # a depth edge may rasterise apart
            assert torch.equal(got["current"], batch["current"])


@pytest.mark.parametrize("kw, turns", [({}, None), ({"rotation_search": True, "turn_margin": 0.0}, None),
                                       ({"rotation_search": True, "turn_margin": 0.0, "align_passes": 1}, None),
                                       ({"rotation_search": True, "turn_margin": 0.0, "align_passes": 1,
                                         "turn_select": "aligned"}, None),
                                       ({"rotation_search": True, "align_passes": 1}, torch.tensor([3, 1]))])
def test_a_step_on_the_desired_images_cached_features_is_the_step_that_computes_them(kw, turns):
    """encode_desired once, then forward(desired_feats=...): the same output as computing the
    desired image's backbone and fine features inside the step, with or without the search,
    the alignment pass and given turns, and for the desired image turned (DesiredFeatures.turned)."""
    torch.manual_seed(1)
    net = CNSNet(small(**kw)).eval()
    torch.nn.init.normal_(net.refiner.net[-1].weight, std=0.1)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    des = torch.roll(cur, shifts=(6, -4), dims=(-2, -1))
    with torch.no_grad():
        goal = net.encode_desired(des)
        assert goal.coarse.shape[:2] == (4, 2) and goal.fine.shape[:2] == (4, 2)
        for k in (0, 1):
            turned = torch.rot90(des, k, dims=(-2, -1))
            a = net(cur, turned, turns=turns)
            b = net(cur, turned, turns=turns, desired_feats=goal.turned(k))
            for name in ("log_norm", "direction", "scores", "confidence", "refined_xy", "align_map"):
                x, y = getattr(a, name), getattr(b, name)
                assert (x is None) == (y is None), name
                if x is not None:
                    torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-4, msg=name)


@pytest.mark.usefixtures("shared_cache")
def test_the_policy_runs_the_backbone_on_the_current_image_alone_once_it_knows_the_goal():
    """NeuralPolicy keeps the desired image's features (all four turns) while the goal image
    stays: after the first step the backbone sees one image a coarse matching, and a new goal
    image (without reset) is encoded afresh, so its step equals a fresh policy's."""
    from pathlib import Path

    from cnsdata.control.policy import Observation
    from cnstrain.export import with_model_settings
    from cnstrain.model import load_model
    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
    model = with_model_settings(load_model(weights), ["refine_lk=true", "refine_plane=true", "turn_select=aligned"], weights)
    cur, des, K, T_cur, T_des = rendered_turned_pair([-0.15, 0.1, 0.78])
    sizes = []
    forward = model.backbone.forward
    model.backbone.forward = lambda x, *a, **k: sizes.append(len(x)) or forward(x, *a, **k)
    policy = NeuralPolicy(model, hybrid=False)
    obs = Observation(cur, des, K, 0.8, T_cur, T_des)
    policy.reset(obs)
    for _ in range(3):
        sizes.clear()
        policy.act(obs)
    assert sizes == [1, 1]  # a step: the current image, then the aligned desired one
    other = Observation(cur, np.ascontiguousarray(des[::-1]), K, 0.8, T_cur, T_des)
    sizes.clear()
    policy.act(other)
    assert sizes[0] == 4  # the new goal's four turns encoded
    with torch.inference_mode():
        want = model.encode_desired(policy._tensor(other.desired_rgb))
    assert torch.equal(policy._goal[1].coarse, want.coarse) and torch.equal(policy._goal[1].fine, want.fine)
    policy.reset(other)
    assert policy._goal is None


@pytest.mark.parametrize("cur_own, des_own", [(True, False), (False, True), (True, True)])
def test_the_matcher_on_features_through_its_leading_self_layers_is_the_matcher_on_the_features(cur_own, des_own):
    """MatchingTransformer.own runs the self layers before the first cross layer on one image
    alone; handing its output to forward (cur_own / des_own) gives, bit for bit, what forward
    computes from the plain features (both images' rows in one batch there)."""
    from cnstrain.model.matching import MatchingTransformer

    torch.manual_seed(3)
    m = MatchingTransformer(32, 2, ("self", "self", "cross", "self", "cross")).eval()
    assert m.lead == 2 and MatchingTransformer(32, 2, ("cross", "self")).lead == 0
    f_cur, f_des = torch.randn(2, 16, 32), torch.randn(2, 16, 32)
    with torch.no_grad():
        want = m(f_cur, f_des, (4, 4))
        got = m(m.own(f_cur, (4, 4)) if cur_own else f_cur, m.own(f_des, (4, 4)) if des_own else f_des, (4, 4),
                cur_own=cur_own, des_own=des_own)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert not torch.equal(m.own(f_cur, (4, 4)), f_cur)  # the layers did run


@pytest.mark.usefixtures("shared_cache")
@pytest.mark.parametrize("search", [True, False])
def test_a_closed_loop_step_reusing_the_leading_layers_is_bit_for_bit_the_step_without(search):
    """A step given the goal's features (encode_desired) reuses their pass through the matcher's
    leading self layers and runs the current image's once for its several matchings: on the
    shipped weights and a rendered pair turned by 100 deg, with the quarter-turn search and
    without, every output equals the step that recomputes them at each matching."""
    from pathlib import Path

    from cnstrain.export import with_model_settings
    from cnstrain.model import load_model
    from cnstrain.model.network import DesiredFeatures
    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
    policy = NeuralPolicy.from_checkpoint(weights)
    model = policy.model
    cur, des, *_ = rendered_turned_pair([-0.15, 0.1, 0.78])
    cur, des = policy._tensor(cur), policy._tensor(des)
    kwargs = {} if search else {"turns": torch.zeros(1, dtype=torch.long)}
    calls = []
    own = model.matcher.own
    model.matcher.own = lambda f, grid: calls.append(len(f)) or own(f, grid)
    with torch.inference_mode():
        goal = model.encode_desired(des)
        assert goal.own is not None and calls == [4]
        calls.clear()
        fast = model(cur, des, desired_feats=goal, **kwargs)
        reused = list(calls)
        calls.clear()
        slow = model(cur, des, desired_feats=DesiredFeatures(goal.coarse, goal.fine), **kwargs)
    # reuse: the current image once, then each aligned (warped) desired image; without: every
    # matching runs the leading layers inside forward on both images of each pair
    assert reused == ([1, 4] if search else [1, 1]) and calls == []
    for name in ("log_norm", "direction", "scores", "confidence", "refined_xy", "polished_xy", "align_map", "plane_map"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert torch.equal(torch.nan_to_num(a), torch.nan_to_num(b)), name


def test_warp_grid_is_the_pixel_centres_and_stays_unchanged():
    """warp_to_current's cached pixel grid: the identity map returns the image itself (pixel
    centres sampled, up to fp32 rounding of the sample points), at two sizes, and a warp of
    another batch size in between changes nothing of a later call."""
    gen = torch.Generator().manual_seed(5)
    for size, grid in ((32, (4, 4)), (48, (3, 3))):
        img = torch.randn(3, 3, size, size, generator=gen)
        eye = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
        first = warp_to_current(img, eye, grid)
        torch.testing.assert_close(first, img, rtol=0, atol=1e-4)
        warp_to_current(img[:1], turn_map(1, grid)[None], grid)
        assert torch.equal(warp_to_current(img, eye, grid), first)
