"""Rigid transforms, camera poses and their motion.

Poses are 4 x 4 homogeneous matrices named ``T_a_b``: the pose of frame b expressed in frame
a, so that ``p_a = T_a_b @ p_b``. Camera frames are OpenCV's (x right, y down, z forward).
Rotations go through scipy's :class:`~scipy.spatial.transform.Rotation`; rotation vectors
(axis times angle, radians) are written ``theta_u`` as in the visual-servoing literature.

A camera velocity ``v = [nu; omega]`` is a body twist: linear velocity (m/s) and angular
velocity (rad/s) of the camera, both expressed in the camera's own frame.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

WORLD_UP = np.array([0.0, 0.0, 1.0])


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4 x 4 pose from a 3 x 3 rotation and a translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def skew(w: np.ndarray) -> np.ndarray:
    """[w]x: the matrix with [w]x @ p = w x p."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotvec(R: np.ndarray) -> np.ndarray:
    """theta * u of a rotation matrix (radians, theta in [0, pi]), through the quaternion
    (x, y, z, w >= 0): theta = 2 atan2(|xyz|, w), robust at 0 and at pi. Written out (scipy's
    Rotation costs about 0.1 ms per call; every written sample's label needs one)."""
    x, y, z, w = quat_from_matrix(R)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:  # theta = 2 atan2(s, w) = 2 s to rounding (w = 1)
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])
    k = 2.0 * math.atan2(s, w) / s
    return np.array([k * x, k * y, k * z])


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method: the
    largest of the four squared components sets the division). Written out because scipy's
    Rotation costs about 0.1 ms per call, several times per written sample."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[3] < 0 else 1.0
    return tuple(float(sign * c / n) for c in q)


def rotation_from_rotvec(theta_u: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(theta_u, dtype=np.float64)).as_matrix()


def relative_pose(T_world_des: np.ndarray, T_world_cur: np.ndarray) -> np.ndarray:
    """``T_des_cur``: the pose of the current camera in the desired camera's frame.

    Its rotation is the paper's ^d_c R and its translation ^d t_c (the current camera centre
    seen from the desired camera), so a point p_c in the current frame is at
    ``R @ p_c + t`` in the desired frame.
    """
    return invert_pose(T_world_des) @ T_world_cur


def pose_errors(T_world_des: np.ndarray, T_world_cur: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) between two camera poses."""
    T = relative_pose(T_world_des, T_world_cur)
    return float(np.linalg.norm(T[:3, 3])), float(np.degrees(np.linalg.norm(rotvec(T[:3, :3]))))


def roll_and_tilt(R: np.ndarray) -> tuple[float, float]:
    """(in-plane rotation, tilt), degrees, of a relative camera rotation ``R`` (``T_des_cur``'s).

    The swing-twist decomposition about the optical axis z: R = swing @ twist, twist a rotation
    about z by the in-plane angle (in (-180, 180]: how far the image content turns about the
    principal point), swing a rotation about an axis in the image plane by the tilt (in
    [0, 180]: the angle between the two optical axes, the change of viewpoint out of the
    image plane)."""
    x, y, z, w = quat_from_matrix(R)
    roll = 2.0 * math.degrees(math.atan2(z, w)) if abs(z) + abs(w) > 1e-12 else 180.0
    roll = (roll + 180.0) % 360.0 - 180.0
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(np.asarray(R)[2, 2])))))
    return (180.0 if roll == -180.0 else roll), tilt


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """``T_world_cam`` of a camera at ``eye`` whose optical axis points at ``target``.

    The image's "up" (-y) is the component of ``up`` orthogonal to the optical axis. When the
    axis is parallel to ``up`` the choice is arbitrary; a fixed perpendicular is used.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    y = -(np.asarray(up, dtype=np.float64) - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-9:
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        y = helper - np.dot(helper, z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def hemisphere_pose(
    radius: float, elevation: float, azimuth: float, center: np.ndarray | None = None
) -> np.ndarray:
    """``T_world_cam`` on the upper hemisphere around ``center``, looking at it.

    ``elevation`` (radians) is the angle between the ray centre->camera and the ground plane
    (pi/2 looks straight down); ``azimuth`` (radians) is measured about world z from +x. The
    image's down axis (camera y) points along the meridian towards the ground, which keeps the
    frame smooth through the pole: at elevation pi/2 the image "up" faces away from azimuth.
    """
    c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
    ce, se, ca, sa = np.cos(elevation), np.sin(elevation), np.cos(azimuth), np.sin(azimuth)
    radial = np.array([ce * ca, ce * sa, se])
    z = -radial
    y = np.array([se * ca, se * sa, -ce])
    x = np.cross(y, z)
    return make_pose(np.stack([x, y, z], axis=1), c + radius * radial)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of a twist ``xi = [nu; omega]`` (closed form): a 4 x 4 rigid transform."""
    nu, w = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < 1e-8:
        # Second-order Taylor expansion: exact to rounding for such small angles.
        R = np.eye(3) + W + 0.5 * W @ W
        V = np.eye(3) + 0.5 * W + W @ W / 6.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + c * W @ W
    return make_pose(R, V @ nu)


def integrate_velocity(T_world_cam: np.ndarray, v_cam: np.ndarray, dt: float) -> np.ndarray:
    """Move a camera by the body twist ``v_cam`` held constant for ``dt`` seconds.

    ``T(t + dt) = T(t) @ exp(dt * v)``: exact on SE(3) for a constant body velocity. The
    result is re-orthonormalised so long closed loops do not drift off the rotation group.
    """
    T = T_world_cam @ se3_exp(np.asarray(v_cam, dtype=np.float64) * dt)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return T


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether R is orthonormal with determinant +1 (to ``tol``)."""
    R = np.asarray(R, dtype=np.float64)
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)
