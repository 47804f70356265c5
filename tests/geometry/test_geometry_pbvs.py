"""PBVS, its inverse and the log-norm encoding, against closed forms and round trips."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cnsdata.geometry import (
    decode_velocity,
    encode_velocity,
    integrate_velocity,
    inverse_pbvs,
    make_pose,
    pbvs_velocity,
    relative_pose,
    rotvec,
    sigma,
    sigma_inv,
)


def random_pose(rng, max_angle=np.pi * 0.95, max_t=1.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * rng.uniform(0, max_angle)).as_matrix()
    return make_pose(R, rng.uniform(-max_t, max_t, size=3))


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), gain=st.floats(0.1, 5.0))
def test_inverse_pbvs_round_trip(seed, gain):
    T = random_pose(np.random.default_rng(seed))
    T_back = inverse_pbvs(pbvs_velocity(T, gain), gain)
    np.testing.assert_allclose(T_back, T, atol=1e-9, rtol=0)


def _closed_loop(T_world_des, T_world_cur, lam, dt, steps):
    """Integrate PBVS; return (time, |t|, theta, distance of the centre from the first line)."""
    T0 = relative_pose(T_world_des, T_world_cur)
    c0 = T0[:3, 3] / np.linalg.norm(T0[:3, 3])
    T, out = T_world_cur, []
    for k in range(1, steps + 1):
        T = integrate_velocity(T, lam * pbvs_velocity(relative_pose(T_world_des, T)), dt)
        rel = relative_pose(T_world_des, T)
        t = rel[:3, 3]
        off_line = np.linalg.norm(np.cross(t, c0)) / np.linalg.norm(t)
        out.append((k * dt, np.linalg.norm(t), np.linalg.norm(rotvec(rel[:3, :3])), off_line))
    return np.array(out)


def test_pbvs_closed_loop_decays_exponentially_on_a_straight_line():
    rng = np.random.default_rng(0)
    lam = 2.0
    for _ in range(4):
        T_world_des = random_pose(rng, max_t=2.0)
        T_world_cur = T_world_des @ random_pose(rng, max_angle=2.5)
        T0 = relative_pose(T_world_des, T_world_cur)
        t0, theta0 = np.linalg.norm(T0[:3, 3]), np.linalg.norm(rotvec(T0[:3, :3]))
        coarse = _closed_loop(T_world_des, T_world_cur, lam, 2e-3, 750)
        fine = _closed_loop(T_world_des, T_world_cur, lam, 5e-4, 3000)
        for run, dt in [(coarse, 2e-3), (fine, 5e-4)]:
            decay = np.exp(-lam * run[:, 0])
            # Both errors decay as exp(-lambda s), up to the O(lambda dt) integration error.
            assert np.max(np.abs(run[:, 1] / t0 - decay)) < 2 * lam * dt
            assert np.max(np.abs(run[:, 2] / theta0 - decay)) < 2 * lam * dt
        # The camera centre moves on the straight line to the goal: the distance from the line
        # is a discretisation effect that vanishes with dt (first order).
        assert np.max(fine[:, 3]) < 0.3 * np.max(coarse[:, 3]) + 1e-9
        assert np.max(fine[:, 3]) < lam * 5e-4 * theta0


def test_pbvs_is_zero_at_the_goal_and_linear_in_gain():
    T = random_pose(np.random.default_rng(1))
    np.testing.assert_array_equal(pbvs_velocity(np.eye(4)), np.zeros(6))
    np.testing.assert_allclose(pbvs_velocity(T, 3.0), 3.0 * pbvs_velocity(T, 1.0))


def test_sigma_closed_form_and_inverse():
    x = np.linspace(-10, 10, 2001)
    y = sigma(x)
    np.testing.assert_allclose(y[x <= 1], np.exp(x[x <= 1] - 1))
    np.testing.assert_allclose(y[x > 1], x[x > 1])
    np.testing.assert_allclose(sigma_inv(y), x, atol=1e-12)
    assert np.all(np.diff(y) > 0)  # monotone, so the encoding is unique


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-6, 1e3))
def test_velocity_encoding_round_trip(seed, scale):
    v = np.random.default_rng(seed).normal(size=6) * scale
    log_norm, direction = encode_velocity(v)
    assert abs(np.linalg.norm(direction) - 1) < 1e-12
    np.testing.assert_allclose(decode_velocity(log_norm, direction), v, rtol=1e-9)


def test_zero_velocity_encodes_finitely():
    log_norm, direction = encode_velocity(np.zeros(6))
    assert np.isfinite(log_norm) and np.all(direction == 0)
    assert np.all(decode_velocity(log_norm, direction) == 0)
