"""Poses, look-at, hemisphere poses and SE(3) integration."""

import pytest
import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from cnsdata.geometry import (
    Intrinsics,
    hemisphere_pose,
    integrate_velocity,
    invert_pose,
    is_rotation,
    look_at,
    make_pose,
    pose_errors,
    relative_pose,
    se3_exp,
)
from cnsdata.geometry.se3 import skew


def twist_matrix(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = skew(xi[3:])
    X[:3, 3] = xi[:3]
    return X


def test_se3_exp_matches_matrix_exponential():
    rng = np.random.default_rng(0)
    for scale in [1e-10, 1e-4, 0.3, 2.0, 3.1]:
        xi = rng.normal(size=6) * scale
        np.testing.assert_allclose(se3_exp(xi), expm(twist_matrix(xi)), atol=1e-12)


def test_integrate_velocity_composes_in_the_body_frame():
    rng = np.random.default_rng(1)
    T = make_pose(Rotation.random(random_state=2).as_matrix(), rng.normal(size=3))
    v = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.0])
    T2 = integrate_velocity(T, v, 0.5)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3] + T[:3, :3] @ v[:3] * 0.5, atol=1e-12)
    assert is_rotation(T2[:3, :3])


def test_look_at_points_the_optical_axis_at_the_target():
    rng = np.random.default_rng(3)
    K = Intrinsics.canonical(512)
    for _ in range(50):
        eye, target = rng.normal(size=3) * 2, rng.normal(size=3)
        T = look_at(eye, target)
        assert is_rotation(T[:3, :3])
        p_cam = (invert_pose(T) @ np.append(target, 1.0))[:3]
        np.testing.assert_allclose(K.project(p_cam[None])[0], [256, 256], atol=1e-9)
    # Degenerate: looking straight down the up vector still gives a rotation.
    assert is_rotation(look_at([0, 0, 1.0], [0, 0, 0])[:3, :3])


def test_hemisphere_pose_looks_at_center_and_keeps_world_up_up():
    center = np.array([0.1, -0.2, 0.0])
    K = Intrinsics.canonical(128)
    for el in np.radians([10, 45, 89.9, 90]):
        for az in np.linspace(-np.pi, np.pi, 7):
            T = hemisphere_pose(0.7, el, az, center)
            assert is_rotation(T[:3, :3])
            np.testing.assert_allclose(np.linalg.norm(T[:3, 3] - center), 0.7)
            np.testing.assert_allclose(T[2, 3], 0.7 * np.sin(el), atol=1e-12)
            p = (invert_pose(T) @ np.append(center, 1.0))[:3]
            np.testing.assert_allclose(K.project(p[None])[0], [64, 64], atol=1e-9)
            # A point above the centre appears higher in the image (smaller v).
            q = (invert_pose(T) @ np.append(center + [0, 0, 0.05], 1.0))[:3]
            if el < np.radians(89):
                assert K.project(q[None])[0, 1] < 64


def test_relative_pose_and_errors():
    T_world_des = make_pose(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [1, 2, 3])
    T_des_cur = make_pose(Rotation.from_euler("x", 10, degrees=True).as_matrix(), [0.3, 0, 0.4])
    T_world_cur = T_world_des @ T_des_cur
    np.testing.assert_allclose(relative_pose(T_world_des, T_world_cur), T_des_cur, atol=1e-12)
    te, re = pose_errors(T_world_des, T_world_cur)
    assert abs(te - 0.5) < 1e-12 and abs(re - 10) < 1e-9


def test_intrinsics_scaling_keeps_the_field_of_view():
    K = Intrinsics.canonical(512)
    assert K.scaled(128, 128) == Intrinsics.canonical(128)
    np.testing.assert_allclose(K.fov_deg(), Intrinsics.canonical(224).fov_deg())
    np.testing.assert_allclose(K.fov_deg()[0], np.degrees(2 * np.arctan(0.5)))
    p = np.array([[0.1, -0.2, 0.9]])
    np.testing.assert_allclose(K.scaled(128, 96).project(p), K.project(p) * [128 / 512, 96 / 512])


def test_quat_from_matrix_equals_scipy_up_to_sign():
    from cnsdata.geometry import quat_from_matrix

    rots = list(Rotation.random(300, random_state=5)) + [Rotation.from_rotvec(np.pi * np.eye(3)[i]) for i in range(3)]
    rots += [Rotation.identity(), Rotation.from_rotvec([np.pi - 1e-9, 0, 0])]
    for r in rots:
        q = np.array(quat_from_matrix(r.as_matrix()))
        ref = r.as_quat()
        ref = ref if ref[3] >= 0 else -ref
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(q, ref, atol=1e-9) or (abs(q[3]) < 1e-9 and np.allclose(q, -ref, atol=1e-9))
        assert np.allclose(Rotation.from_quat(q).as_matrix(), r.as_matrix(), atol=1e-12)


def test_rotvec_equals_scipy():
    from cnsdata.geometry import rotvec

    rots = list(Rotation.random(300, random_state=6))
    rots += [Rotation.identity(), Rotation.from_rotvec([1e-14, -2e-14, 0]), Rotation.from_rotvec([0, 3e-7, 0])]
    rots += [Rotation.from_rotvec((np.pi - 1e-9) * np.eye(3)[i]) for i in range(3)]
    for r in rots:
        np.testing.assert_allclose(rotvec(r.as_matrix()), r.as_rotvec(), atol=1e-9)
    for i in range(3):  # at pi the sign of the axis is arbitrary; the rotation is not
        got = rotvec(Rotation.from_rotvec(np.pi * np.eye(3)[i]).as_matrix())
        assert abs(np.linalg.norm(got) - np.pi) < 1e-9
        np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), Rotation.from_rotvec(np.pi * np.eye(3)[i]).as_matrix(), atol=1e-9)


def test_roll_and_tilt_recover_a_composed_swing_and_twist():
    """R = swing(tilt about an in-plane axis) @ twist(roll about z): both angles come back, the
    roll with its sign and wrapped to (-180, 180], for any in-plane axis of the swing."""
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import roll_and_tilt

    rng = np.random.default_rng(3)
    for _ in range(200):
        roll, tilt, axis_deg = rng.uniform(-179.9, 179.9), rng.uniform(0.0, 170.0), rng.uniform(0.0, 360.0)
        a = np.radians(axis_deg)
        swing = Rotation.from_rotvec(np.radians(tilt) * np.array([np.cos(a), np.sin(a), 0.0]))
        R = (swing * Rotation.from_euler("z", roll, degrees=True)).as_matrix()
        got_roll, got_tilt = roll_and_tilt(R)
        assert got_roll == pytest.approx(roll, abs=1e-6) and got_tilt == pytest.approx(tilt, abs=1e-6)
    assert roll_and_tilt(Rotation.from_euler("z", 180, degrees=True).as_matrix()) == pytest.approx((180.0, 0.0))
    assert roll_and_tilt(Rotation.from_euler("z", 270, degrees=True).as_matrix()) == pytest.approx((-90.0, 0.0))
