"""Velocity denormalisation: identity, closed forms, and a better fit to real correspondences."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cnsdata.geometry import (
    Intrinsics,
    adapt_pose_to_camera,
    denormalize_velocity,
    inverse_pbvs,
    make_pose,
    normalized_label,
    pbvs_velocity,
    rotvec,
)
from cnsdata.geometry.denormalize import triangulate_depths
from cnsdata.geometry.se3 import invert_pose, skew

K_CAN = Intrinsics.canonical(512)


def focal_camera(s):
    return Intrinsics(512 * s, 512 * s, 256.0, 256.0, 512, 512)


def moderate_pose(rng):
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    return make_pose(R, rng.uniform(-0.3, 0.3, size=3))


@pytest.mark.parametrize("method", ["essential", "pnp"])
def test_identity_at_unit_focal_ratio(method):
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = pbvs_velocity(moderate_pose(rng))
        out = denormalize_velocity(v, K_CAN, 1.0, K_CAN, method=method)
        np.testing.assert_allclose(out, v, atol=1e-7 if method == "pnp" else 1e-9)


def test_scene_scale_scales_linear_velocity_only():
    v = pbvs_velocity(moderate_pose(np.random.default_rng(1)))
    for d in [0.2, 1.0, 5.0]:
        out = denormalize_velocity(v, K_CAN, d, K_CAN)
        np.testing.assert_allclose(out[:3], d * v[:3], atol=1e-9)
        np.testing.assert_allclose(out[3:], v[3:], atol=1e-9)


@pytest.mark.parametrize("s", [0.5, 1.5, 3.0])
@pytest.mark.parametrize("method", ["essential", "pnp"])
def test_motion_along_and_about_the_optical_axis_is_focal_invariant(s, method):
    # Magnification and in-plane rotation do not depend on the focal length: the answer for
    # any focal ratio is the canonical pose itself.
    for tz, angle in [(0.3, 0.0), (-0.2, 0.7), (0.0, 1.2), (0.25, -2.0)]:
        T = make_pose(Rotation.from_euler("z", angle).as_matrix(), [0, 0, tz])
        out = adapt_pose_to_camera(T, K_CAN, focal_camera(s), method)
        np.testing.assert_allclose(out, T, atol=1e-7)


def sampson_error(R, t, x_c, x_d):
    E = skew(t / max(np.linalg.norm(t), 1e-12)) @ R
    xc = np.concatenate([x_c, np.ones((len(x_c), 1))], 1)
    xd = np.concatenate([x_d, np.ones((len(x_d), 1))], 1)
    Ex, Etx = xc @ E.T, xd @ E
    num = np.sum(xd * Ex, 1) ** 2
    return float(np.mean(num / (Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2)))


@pytest.mark.parametrize("s", [0.5, 1.5])
def test_denormalised_pose_explains_real_correspondences_better(s):
    rng = np.random.default_rng(7)
    K_real = focal_camera(s)
    ratios, rot_real, rot_can = [], [], []
    trials = 12
    for _ in range(trials):
        # A random point cloud around depth 1 in the real desired camera, and a real motion.
        P_d = np.column_stack([rng.uniform(-0.25, 0.25, (200, 2)) / s, rng.uniform(0.8, 1.2, 200)])
        T_true = moderate_pose(rng)
        P_c = P_d @ invert_pose(T_true)[:3, :3].T + invert_pose(T_true)[:3, 3]
        p_c, p_d = K_real.project(P_c), K_real.project(P_d)
        # What a perfect canonical-camera policy answers: the rigid motion that best explains
        # these pixels under the canonical K (independent solver: OpenCV's five-point method).
        xc_can, xd_can = K_CAN.normalized(p_c), K_CAN.normalized(p_d)
        E, _ = cv2.findEssentialMat(xc_can, xd_can, np.eye(3), method=cv2.LMEDS)
        _, R, t, _ = cv2.recoverPose(E[:3], xc_can, xd_can, np.eye(3))
        t = t.ravel()
        _, Zd = triangulate_depths(R, t, xc_can, xd_can)
        T_can = make_pose(R, t / np.median(Zd))
        T_real = adapt_pose_to_camera(T_can, K_CAN, K_real)
        xc_real, xd_real = K_real.normalized(p_c), K_real.normalized(p_d)
        e_real = sampson_error(T_real[:3, :3], T_real[:3, 3], xc_real, xd_real)
        e_raw = sampson_error(T_can[:3, :3], T_can[:3, 3], xc_real, xd_real)
        ratios.append(e_real / e_raw)
        rot_real.append(np.linalg.norm(rotvec(T_real[:3, :3].T @ T_true[:3, :3])))
        rot_can.append(np.linalg.norm(rotvec(T_can[:3, :3].T @ T_true[:3, :3])))
    # The focal change is not a rigid motion, so neither pose fits exactly; the denormalised
    # one explains the real pixels much better, and its rotation is closer to the truth.
    assert np.median(ratios) < 1.0
    assert np.median(rot_real) < np.median(rot_can)


def test_label_round_trip_through_a_non_canonical_camera():
    # Labels for a non-canonical camera, denormalised again, come back close to the true PBVS
    # (both maps are fits, not exact inverses: see the module docstring), exactly at the goal.
    rng = np.random.default_rng(3)
    K_real = Intrinsics(700.0, 700.0, 256.0, 256.0, 512, 512)
    rel = []
    for _ in range(30):
        T = moderate_pose(rng)
        label = normalized_label(T, 0.8, K_real=K_real, K_canonical=K_CAN)
        v = denormalize_velocity(label, K_real, 0.8, K_CAN)
        rel.append(np.linalg.norm(v - pbvs_velocity(T)) / np.linalg.norm(pbvs_velocity(T)))
        assert np.dot(v, pbvs_velocity(T)) > 0  # still a descent direction
    assert np.median(rel) < 0.1
    goal = normalized_label(np.eye(4), 0.8, K_real=K_real, K_canonical=K_CAN)
    np.testing.assert_allclose(denormalize_velocity(goal, K_real, 0.8, K_CAN), np.zeros(6), atol=1e-12)


def test_degenerate_inputs_stay_finite():
    for v in [np.zeros(6), np.full(6, 1e-14), np.array([0, 0, 0, 0, 0, 1e-3]), np.array([1e-10, 0, 0, 0, 0, 0])]:
        for s in [0.5, 1.0, 2.0]:
            out = denormalize_velocity(v, focal_camera(s), 0.7, K_CAN)
            assert np.all(np.isfinite(out))
    # A pure rotation about a tilted axis: the answer is still a rotation with no translation.
    T = inverse_pbvs(np.array([0, 0, 0, 0.2, -0.1, 0.3]))
    out = adapt_pose_to_camera(T, K_CAN, focal_camera(2.0))
    assert np.allclose(out[:3, 3], 0) and np.allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3))
