"""Position-based visual servoing (PBVS) and the velocity encoding the policy predicts.

The paper's PBVS law (its eq. PBVS_straight), with ``T_des_cur = (R, t)`` the pose of the
current camera in the desired camera frame and theta*u the rotation vector of R::

    nu    = -lambda R^T t        (linear velocity, current camera frame)
    omega = -lambda theta u      (angular velocity, current camera frame)

Under this law t decays as exp(-lambda s) along a straight line and theta as exp(-lambda s).
Labels are PBVS with lambda = 1 of the relative pose in the unit world (translation divided by
the scene scale d*); the closed loop multiplies by its own gain.

The network predicts the velocity as a log-norm l and a direction: v = sigma(l) dir / |dir|
with sigma(x) = exp(x - 1) for x <= 1 and x otherwise (continuous with slope 1 at x = 1).
"""

from __future__ import annotations

import numpy as np

from .se3 import make_pose, rotation_from_rotvec, rotvec

MIN_NORM = 1e-12
"""Velocity norms below this are treated as zero when encoding (l = sigma^-1(MIN_NORM))."""


def pbvs_velocity(T_des_cur: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Camera velocity [nu; omega] (6,) that drives ``T_des_cur`` to the identity."""
    R, t = T_des_cur[:3, :3], T_des_cur[:3, 3]
    return np.concatenate([-gain * R.T @ t, -gain * rotvec(R)])


def inverse_pbvs(v: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """The relative pose ``T_des_cur`` whose PBVS velocity is ``v``.

    Exact inverse of :func:`pbvs_velocity` for rotation angles below pi: theta u = -omega /
    lambda, R = exp(theta u), t = -R nu / lambda.
    """
    v = np.asarray(v, dtype=np.float64)
    R = rotation_from_rotvec(-v[3:] / gain)
    return make_pose(R, -R @ v[:3] / gain)


def sigma(x):
    """The paper's log-norm map: exp(x - 1) for x <= 1, x for x > 1 (works on arrays)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 1.0, np.exp(np.minimum(x, 1.0) - 1.0), x)


def sigma_inv(y):
    """Inverse of :func:`sigma` for y > 0: log(y) + 1 for y <= 1, y for y > 1."""
    y = np.maximum(np.asarray(y, dtype=np.float64), MIN_NORM)
    return np.where(y <= 1.0, np.log(np.minimum(y, 1.0)) + 1.0, y)


def encode_velocity(v: np.ndarray) -> tuple[float, np.ndarray]:
    """(log-norm l, unit direction) of a velocity; a zero velocity gets direction 0."""
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    direction = v / n if n > MIN_NORM else np.zeros_like(v)
    return float(sigma_inv(n)), direction


def decode_velocity(log_norm: float, direction: np.ndarray) -> np.ndarray:
    """v = sigma(l) * dir / |dir| (a zero direction gives a zero velocity)."""
    d = np.asarray(direction, dtype=np.float64)
    n = float(np.linalg.norm(d))
    if n <= MIN_NORM:
        return np.zeros_like(d)
    return float(sigma(log_norm)) * d / n
