"""The benchmark's policies against independent truths: the canonical-camera oracle equals
PBVS on the true pose when the camera is canonical (the unaware one: without d*) and closed
loops converge with denormalisation on under f x 0.5 and x 1.5; the classical pose pipeline recovers a known motion from exact
correspondences IBVS gives the closed-form velocity of a sideways shift; SIFT-PBVS servos an easy rendered episode; Kalman smoothing."""

import dataclasses

import numpy as np
import pytest

from cnsdata.control.baselines import FeatureIBVS, FeaturePBVS
from cnsdata.control.policy import Observation
from cnsdata.geometry import Intrinsics, hemisphere_pose, invert_pose, make_pose, pbvs_velocity, relative_pose
from cnsdata.sim.render import Renderer
from cnstrain.evaluate.bench import BenchCamera, BenchRecipe, LoopConfig, build_benchmark
from cnstrain.evaluate.loop import BenchObservation, run_episode
from cnstrain.evaluate.oracles import CanonicalOracle
from cnstrain.evaluate.smoothing import KalmanSmoothed


def _bench(focal, distance, n=2, size=64, seed=11):
    return build_benchmark(BenchRecipe(name="t-pol", seed=seed, episodes=n, camera_distance_scale=distance,
                                       camera=BenchCamera(size, size, focal_scale=focal)))


def _observation(ep, renderer, T_cur):
    renderer.load_scene(ep.spec)
    des = renderer.render(ep.T_world_des, ep.K, depth=True)
    return BenchObservation(des.rgb, des.rgb, ep.K, ep.d_star, T_cur, ep.T_world_des, desired_depth=des.depth)


def _cos(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_canonical_oracle_is_pbvs_for_the_canonical_camera():
    bench = _bench(1.0, 1.0, n=1)
    ep = bench.episodes[0]
    with Renderer(64, 64) as r:
        obs = _observation(ep, r, ep.T_world_cur)
        for aware in (True, False):
            pol = CanonicalOracle(aware=aware)
            pol.reset(obs)
            v = pol.act(obs)
            truth = pbvs_velocity(relative_pose(ep.T_world_des, ep.T_world_cur))
            if not aware:  # no d*: the unit-world translation
                truth[:3] /= ep.d_star
            np.testing.assert_allclose(v[3:], truth[3:], atol=1e-6)
            if aware:  # through the essential-matrix denormalisation fit at focal ratio 1
                assert _cos(v, truth) > 0.999
            else:
                np.testing.assert_allclose(v[:3], truth[:3], atol=1e-6)


@pytest.mark.parametrize("focal", [0.5, 1.5])
def test_aware_canonical_oracle_converges_under_a_focal_change(focal):
    bench = _bench(focal, focal, n=1)
    with Renderer(64, 64) as r:
        for ep in bench.episodes:
            res = run_episode(CanonicalOracle(aware=True), ep, r, bench.recipe.loop)
            assert res.success and res.stop_reason == "converged"
            assert res.re_deg < 0.5 and res.te_mm < 0.01 * ep.d_star * 1e3


def test_feature_pbvs_recovers_a_known_motion_from_exact_correspondences():
    rng = np.random.default_rng(0)
    K = Intrinsics.canonical(128)
    T_des = hemisphere_pose(0.7, np.radians(80), 0.3)
    T_cur = hemisphere_pose(0.6, np.radians(60), 1.0)
    P = np.c_[rng.uniform(-0.2, 0.2, (100, 2)), np.zeros(100)]  # points on the ground plane z = 0 ...
    P[:50, 2] = rng.uniform(0.0, 0.1, 50)  # ... and above it (not all coplanar)

    def pixels(T):
        Pc = P @ invert_pose(T)[:3, :3].T + invert_pose(T)[:3, 3]
        return K.project(Pc)

    pol = FeaturePBVS("sift")
    pol.matcher.match = lambda rgb: (pixels(T_cur), pixels(T_des))
    truth = relative_pose(T_des, T_cur)
    Zd = (P @ invert_pose(T_des)[:3, :3].T + invert_pose(T_des)[:3, 3])[:, 2]
    T = pol.estimate_pose(Observation(None, None, K, float(np.median(Zd))))
    np.testing.assert_allclose(T[:3, :3], truth[:3, :3], atol=1e-6)
    np.testing.assert_allclose(T[:3, 3], truth[:3, 3], rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def easy_episode():
    """A textured 128 px episode whose initial pose is the desired one moved 4 cm and turned 8 deg."""
    bench = _bench(1.0, 1.0, n=1, size=128, seed=27)
    ep = bench.episodes[0]
    from scipy.spatial.transform import Rotation

    dT = make_pose(Rotation.from_rotvec(np.radians(8.0) * np.array([0.3, -0.2, 0.93])).as_matrix(),
                   np.array([0.03, -0.02, 0.02]))
    return dataclasses.replace(ep, T_world_cur=ep.T_world_des @ dT)


def test_sift_pbvs_servos_an_easy_episode(easy_episode):
    with Renderer(128, 128) as r:
        res = run_episode(FeaturePBVS("sift"), easy_episode, r, LoopConfig(max_steps=150))
    assert res.success, res.record()
    # SIFT on 128 px images loses its matches before the goal on this scene (stop reason
    # "lost"); how close it gets depends on texture detail (TE 41 -> 16-26 mm for texture
    # limits 4096-256 px), so the check is that both errors shrink by a third.
    assert res.te_mm < 2 / 3 * res.initial_te_mm and res.re_deg < 2 / 3 * res.initial_re_deg


def test_ibvs_closed_form_for_a_sideways_shift_of_a_fronto_parallel_plane():
    """Points on a plane at depth d* parallel to both images, the current camera shifted by t
    along x: s - s* = -t / d* for every point, which v = (-t, 0, 0, 0, 0, 0) explains exactly
    with the interaction matrix at depth d* (L full rank, so the least-squares answer is it)."""
    rng = np.random.default_rng(1)
    K, d_star, t = Intrinsics.canonical(128), 0.7, 0.03
    P = np.c_[rng.uniform(-0.25, 0.25, (60, 2)), np.full(60, d_star)]  # desired camera frame
    p_d = K.project(P)
    p_c = K.project(P - np.array([t, 0.0, 0.0]))
    pol = FeatureIBVS("orb")
    pol.matcher.match = lambda rgb: (p_c, p_d)
    pol.matcher.essential_inliers = lambda a, b, K: (None, None)
    v = pol.act(Observation(None, None, K, d_star))
    np.testing.assert_allclose(v, [-t, 0, 0, 0, 0, 0], atol=1e-9)


def test_no_matches_means_zero_velocity_and_a_flag():
    flat = np.full((64, 64, 3), 128, np.uint8)
    obs = Observation(flat, flat, Intrinsics.canonical(64), 0.7)
    for pol in (FeaturePBVS("sift"), FeatureIBVS("orb")):
        pol.reset(obs)
        assert np.all(pol.act(obs) == 0) and pol.last_failed


class _Sequence:
    uses_images, name, last_failed = False, "seq", False

    def __init__(self, values):
        self.values, self.i = list(values), 0

    def reset(self, obs):
        self.i = 0

    def act(self, obs):
        self.i += 1
        return self.values[self.i - 1]


def test_kalman_keeps_a_constant_and_reduces_noise():
    obs = Observation(None, None, Intrinsics.canonical(64), 0.5)
    const = np.array([0.1, -0.2, 0.05, 0.01, 0.02, -0.03])
    k = KalmanSmoothed(_Sequence([const] * 50))
    k.reset(obs)
    out = np.array([k.act(obs) for _ in range(50)])
    np.testing.assert_allclose(out[-1], const, atol=1e-9)
    rng = np.random.default_rng(0)
    noisy = [const + rng.normal(0, 0.02, 6) for _ in range(300)]
    k = KalmanSmoothed(_Sequence(noisy), q=0.01, r=4e-4)
    k.reset(obs)
    out = np.array([k.act(obs) for _ in range(300)])
    assert np.std(out[100:] - const) < 0.5 * np.std(np.array(noisy)[100:] - const)


class _Failing(_Sequence):
    """A scripted policy whose None entries are steps without an estimate (zero, flagged)."""

    def act(self, obs):
        v = super().act(obs)
        self.last_failed = v is None
        return np.zeros(6) if v is None else v


def test_kalman_commands_zero_without_an_estimate_and_starts_afresh_after():
    """A step on which the wrapped policy has no estimate commands zero, not the filter's
    extrapolation of the steps before (which would keep the camera moving on nothing), and the
    first estimate after it is taken as it is (a new filter starts at its first measurement)."""
    obs = Observation(None, None, Intrinsics.canonical(64), 0.5)
    a, b = np.array([0.1, -0.2, 0.05, 0.01, 0.02, -0.03]), np.array([-0.05, 0.1, 0.0, 0.02, 0.0, 0.01])
    k = KalmanSmoothed(_Failing([a] * 20 + [None] * 3 + [b] * 5))
    k.reset(obs)
    out = [k.act(obs) for _ in range(28)]
    assert np.abs(out[19] - a).max() < 1e-6
    assert all(np.array_equal(v, np.zeros(6)) for v in out[20:23])
    np.testing.assert_array_equal(out[23], b)


def test_a_confidence_gate_replays_offline_from_the_recorded_confidence():
    """The loop records the policy's per-step confidence (``EpisodeResult.confidence``; NaN for
    a policy that reports none), and the gate reads exactly that: a threshold chosen from the
    ungated run's record fires the gated run on the predicted step, the two runs agree bit for
    bit until then, and the episode ends lost ``lost_patience`` steps later with no confidence
    recorded once the network no longer runs. So a gate can be tuned on eval folders alone."""
    from pathlib import Path

    from cnstrain.policy import NeuralPolicy

    weights = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
    ep = _bench(1.0, 1.0, n=1, size=128, seed=5).episodes[0]
    loop = LoopConfig(max_steps=8, lost_patience=3)
    with Renderer(128, 128) as r:
        free = run_episode(NeuralPolicy.from_checkpoint(weights, unsure_confidence=0.0), ep, r, loop)  # no gate
        c = free.confidence
        assert c.shape == (free.steps,) == (8,) and np.all((c > 0) & (c < 1))
        m, after = 2, 3  # steps 3 and 4 counted first: the gate fires on step 4 (0-based) if both are below C
        C = float(max(c[after], c[after + 1])) * 1.0001
        fire = next(i for i in range(after + m - 1, len(c)) if np.all(c[i - m + 1:i + 1] < C))
        gated = run_episode(NeuralPolicy.from_checkpoint(weights, unsure_confidence=C, unsure_steps=m,
                                                         unsure_after=after), ep, r, loop)
        oracle = run_episode(CanonicalOracle(), ep, r, loop)
    assert fire == after + m - 1 == 4
    np.testing.assert_array_equal(gated.velocities[:fire], free.velocities[:fire])
    np.testing.assert_array_equal(gated.confidence[:fire + 1], c[:fire + 1])
    assert not gated.velocities[fire:].any() and np.isnan(gated.confidence[fire + 1:]).all()
    assert gated.stop_reason == "lost" and gated.steps == fire + loop.lost_patience
    assert np.isnan(oracle.confidence).all() and len(oracle.confidence) == oracle.steps
