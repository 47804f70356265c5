"""Closed loop with the PBVS oracle on a few 64 px episodes: it reaches every desired pose,
its camera centre moves on a straight line, its rotation error decays by exactly (1 - gain dt)
per step, and the stop rules fire as
documented on policies built to trigger them."""

import numpy as np
import pytest

from cnsdata.control.policy import PBVSOracle
from cnsdata.geometry import pose_errors
from cnsdata.sim.render import Renderer
from cnstrain.evaluate.bench import BenchCamera, BenchRecipe, LoopConfig, build_benchmark
from cnstrain.evaluate.loop import SPEED_RATIO_COSINE, is_success, run_episode, speed_ratio
from cnstrain.evaluate.metrics import summarise


def _oracle():
    pol = PBVSOracle()
    pol.uses_images = False  # reads no image: the loop skips the per-step render (as `cnstrain eval` does)
    return pol


@pytest.fixture(scope="module")
def bench():
    return build_benchmark(BenchRecipe(name="t-oracle", seed=3, episodes=3, camera=BenchCamera(64, 64)))


@pytest.fixture(scope="module")
def renderer():
    with Renderer(64, 64) as r:
        yield r


def test_oracle_reaches_every_desired_pose(bench, renderer):
    loop = bench.recipe.loop
    for ep in bench.episodes:
        res = run_episode(_oracle(), ep, renderer, loop)
        assert res.success and res.stop_reason == "converged"
        # The reported error is the one of the last recorded pose, measured independently here.
        assert res.te_mm < 1.0 and res.re_deg < 0.1
        assert res.te_mm == pytest.approx(res.errors[-1, 0])
        assert np.linalg.norm(res.positions[-1] - ep.T_world_des[:3, 3]) * 1e3 == pytest.approx(res.te_mm, abs=1e-9)
        # PBVS moves the camera centre on a straight line to the goal.
        assert res.path_ratio == pytest.approx(1.0, abs=1e-3)
        # It commands the expert's own velocity: as fast as the expert on every step.
        assert res.record()["speed_ratio"] == pytest.approx(1.0, abs=1e-12)
        # Under PBVS theta shrinks by (1 - gain dt) per step (rotation about a fixed axis).
        k = np.arange(30)
        expected = res.initial_re_deg * (1 - loop.gain * loop.dt) ** k
        np.testing.assert_allclose(res.errors[:30, 1], expected, rtol=1e-6)


class _Slow:
    """PBVS of the true pose at a fraction of its speed: the right direction, closing slowly."""

    uses_images = False

    def __init__(self, scale):
        self.inner, self.scale, self.name = _oracle(), scale, "slow"

    def reset(self, obs):
        self.inner.reset(obs)

    def act(self, obs):
        return self.scale * np.asarray(self.inner.act(obs), dtype=float)


def test_speed_ratio_reads_how_much_slower_a_right_headed_policy_closes(bench, renderer):
    loop = LoopConfig(max_steps=60)
    res = run_episode(_Slow(0.3), bench.episodes[0], renderer, loop)
    assert res.steps == 60 and not res.success  # too slow for 60 steps
    assert res.record()["speed_ratio"] == pytest.approx(0.3, abs=1e-9)


def test_speed_ratio_skips_the_steps_that_head_elsewhere():
    e = np.array([[1.0, 0, 0, 0, 0, 0]] * 5)
    # cosines 1, 1, 1, 0 (orthogonal), 0.8 (below the threshold); speeds 0.2, 0.5, 0.4, 3, 7
    v = np.array([[0.2, 0, 0, 0, 0, 0], [0.5, 0, 0, 0, 0, 0], [0.4, 0, 0, 0, 0, 0],
                  [0, 3.0, 0, 0, 0, 0], [5.6, 4.2, 0, 0, 0, 0]])
    nv, ne = np.linalg.norm(v, axis=1), np.linalg.norm(e, axis=1)
    d = {"cosine": (v * e).sum(1) / (nv * ne), "speed": nv, "expert_speed": ne}
    assert d["cosine"][4] == pytest.approx(0.8) and 0.8 < SPEED_RATIO_COSINE
    assert speed_ratio(d) == pytest.approx(0.4)
    d["cosine"] = np.array([np.nan, 0.5, -1.0, 0.0, 0.89])
    assert speed_ratio(d) is None


def test_summary_speed_ratio_is_the_median_of_the_episodes_that_have_one():
    base = {"success": True, "stop_reason": "converged", "steps": 10, "te_mm": 1.0, "re_deg": 0.1,
            "act_seconds": 0.1, "failed_steps": 0, "initial_re_deg": 10.0}
    recs = [dict(base, speed_ratio=r) for r in (0.2, 0.4, None, 1.0)]
    assert summarise(recs)["speed_ratio"] == {"median": pytest.approx(0.4), "episodes": 3}
    assert summarise([base, dict(base, speed_ratio=None)])["speed_ratio"] is None


class _Constant:
    uses_images = False

    def __init__(self, v, failed=False):
        self.v, self.last_failed, self.name = np.asarray(v, dtype=float), failed, "constant"

    def reset(self, obs):
        pass

    def act(self, obs):
        return self.v


@pytest.mark.parametrize("v, reason", [
    (np.zeros(6), "converged"),
    ([0.0, 0.0, -5.0, 0.0, 0.0, 0.0], "diverged"),   # backwards along the optical axis, far away
    ([0.0, 0.0, 5.0, 0.0, 0.0, 0.0], "below_ground"),  # forwards through the ground
])
def test_stop_rules(bench, renderer, v, reason):
    res = run_episode(_Constant(v), bench.episodes[0], renderer, bench.recipe.loop)
    assert res.stop_reason == reason
    assert not res.success


def test_lost_policy_stops_after_its_patience(bench, renderer):
    loop = LoopConfig(lost_patience=4)
    res = run_episode(_Constant(np.zeros(6), failed=True), bench.episodes[0], renderer, loop)
    assert (res.stop_reason, res.steps, res.failed_steps) == ("lost", 4, 4)


def test_success_rule_uses_d_star():
    loop = LoopConfig()
    assert is_success(0.099, 9.9, 1.0, loop) and not is_success(0.101, 1.0, 1.0, loop)
    assert not is_success(0.01, 10.1, 1.0, loop) and is_success(0.49, 1.0, 5.0, loop)


def test_initial_errors_match_the_manifest(bench):
    for ep in bench.episodes:
        d = ep.to_dict()
        # the manifest's errors are those of its poses as stored (10 significant digits)
        assert (d["initial_te_m"], d["initial_re_deg"]) == pytest.approx(pose_errors(ep.T_world_des, ep.T_world_cur), rel=1e-9)


def test_hybrid_law_keeps_the_scene_in_view_where_pbvs_loses_it():
    """Episode 6 of the committed f x 1.5 set: PBVS on the true pose (a straight line in space)
    takes the scene centre out of the narrow view for many steps; the hybrid (2.5-D) law on the
    same true pose keeps it in view and still converges."""
    from pathlib import Path

    from cnstrain.evaluate.bench import read_manifest
    from cnstrain.evaluate.oracles import HybridOracle

    bench = read_manifest(Path(__file__).resolve().parents[2] / "manifests" / "benchmarks" / "sim-v1-f1.5-d1.5.json")
    ep = bench.episodes[6]
    with Renderer(ep.K.width, ep.K.height) as r:
        pbvs = run_episode(_oracle(), ep, r, bench.recipe.loop)
        hybrid = run_episode(HybridOracle(), ep, r, bench.recipe.loop)
    assert pbvs.success and hybrid.success
    assert pbvs.out_of_view_steps > 10 and hybrid.out_of_view_steps == 0
