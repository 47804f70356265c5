"""The hybrid (2.5-D) law: Jacobian against finite differences, and closed-loop behaviour."""

import numpy as np
from scipy.spatial.transform import Rotation

from cnsdata.geometry import (
    dual_softmax_confidence,
    gravity_centres,
    hybrid_error,
    hybrid_jacobian,
    hybrid_velocity,
    integrate_velocity,
    make_pose,
    relative_pose,
    se3_exp,
    use_hybrid,
)
from cnsdata.geometry.se3 import invert_pose


def error_of(T_des_cur, X_des):
    """Hybrid error for a world point X (desired frame) seen by both cameras."""
    P_c = (invert_pose(T_des_cur) @ np.append(X_des, 1))[:3]
    return hybrid_error(T_des_cur, P_c[:2] / P_c[2], X_des[:2] / X_des[2]), P_c


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(30):
        T = make_pose(Rotation.from_rotvec(rng.normal(size=3) * 0.8).as_matrix(), rng.uniform(-0.3, 0.3, 3))
        X = np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(0.8, 1.5)])
        e0, P_c = error_of(T, X)
        J = hybrid_jacobian(T, P_c[:2] / P_c[2], P_c[2])
        h = 1e-6
        J_num = np.zeros((6, 6))
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = h
            J_num[:, k] = (error_of(T @ se3_exp(xi), X)[0] - error_of(T @ se3_exp(-xi), X)[0]) / (2 * h)
        np.testing.assert_allclose(J, J_num, atol=1e-6)


def test_hybrid_law_converges_and_moves_the_gravity_centre_straight():
    rng = np.random.default_rng(1)
    for _ in range(5):
        T_world_des = make_pose(np.eye(3), np.zeros(3))
        X = np.array([0.05, -0.03, 1.0])
        T_world_cur = make_pose(Rotation.from_rotvec(rng.normal(size=3) * 0.4).as_matrix(), rng.uniform(-0.2, 0.2, 3))
        x_des = X[:2] / X[2]
        start = None
        off_line = []
        T = T_world_cur
        for _ in range(700):
            rel = relative_pose(T_world_des, T)
            e, P_c = error_of(rel, X)
            x_cur = P_c[:2] / P_c[2]
            if start is None:
                start = x_cur - x_des
            d = x_cur - x_des
            off_line.append(abs(d[0] * start[1] - d[1] * start[0]) / np.linalg.norm(start))
            v = hybrid_velocity(rel, x_cur, x_des, Z_des=X[2])
            T = integrate_velocity(T, 2.0 * v, 0.01)
        rel = relative_pose(T_world_des, T)
        assert np.linalg.norm(rel[:3, 3]) < 1e-4
        assert np.linalg.norm(Rotation.from_matrix(rel[:3, :3]).as_rotvec()) < 1e-4
        assert max(off_line) < 0.05 * np.linalg.norm(start)


def test_gravity_centres_and_switch():
    rng = np.random.default_rng(2)
    xc = rng.uniform(0, 8, (16, 2))
    xd = rng.uniform(0, 8, (16, 2))
    perm = rng.permutation(16)
    S = np.eye(16)[perm]  # current patch i matches desired patch perm[i]
    g_c, g_d = gravity_centres(S, np.ones(16), xc, xd)
    np.testing.assert_allclose(g_c, xc.mean(0))
    np.testing.assert_allclose(g_d, xd[perm].mean(0))
    # Dual softmax of a sharp permutation is confident everywhere; of flat logits, 1/N.
    np.testing.assert_allclose(dual_softmax_confidence(50 * S), np.ones(16), atol=1e-6)
    np.testing.assert_allclose(dual_softmax_confidence(np.zeros((16, 16))), np.full(16, 1 / 16))
    assert use_hybrid([0, 0], [1, 0], 64) and not use_hybrid([0, 0], [0.7, 0], 64)
