"""The hybrid (2.5-D) visual servo law of the paper's "Safe Velocity Control" (Malis 1999).

Error, with ``T_des_cur = (R, t)`` and normalised image coordinates of the gravity centres::

    e = [ t ; x_g^c - x_g^d ; (theta u)_z ]        (6,)

Its time derivative is ``e_dot = J v`` for the camera velocity v = [nu; omega] in the current
frame, with::

    d t / dt        = R nu
    d x_g^c / dt    = L(x_g^c, Z) v     (the interaction matrix of an image point at depth Z)
    d theta u / dt  = J_r^-1(theta u) omega     (right Jacobian inverse of SO(3); z row kept)

and the law is ``v = -lambda J^-1 e``: the camera centre still moves straight to the goal while
the gravity centre of the image goes straight to its goal in the image, keeping the scene in
view. The paper switches to plain PBVS when the gravity centres are within 0.1 sqrt(N16)
patches of each other.
"""

from __future__ import annotations

import numpy as np

from .se3 import rotvec, skew


def dual_softmax_confidence(logits: np.ndarray) -> np.ndarray:
    """C^i = sum_j S_c->d[i, j] * S_d->c[i, j] for correlation logits [N_c, N_d]."""
    a = logits - logits.max(axis=1, keepdims=True)
    s_cd = np.exp(a)
    s_cd /= s_cd.sum(axis=1, keepdims=True)
    b = logits - logits.max(axis=0, keepdims=True)
    s_dc = np.exp(b)
    s_dc /= s_dc.sum(axis=0, keepdims=True)
    return (s_cd * s_dc).sum(axis=1)


def gravity_centres(
    S_cd: np.ndarray, confidence: np.ndarray, x_cur: np.ndarray, x_des: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-weighted gravity centres (X_g^c, X_g^d) (2,) each.

    ``S_cd`` [N_c, N_d] is the score matrix (rows sum to 1), ``confidence`` [N_c] the
    dual-softmax confidence, ``x_cur`` [N_c, 2] and ``x_des`` [N_d, 2] patch coordinates (any
    unit; the result is in the same unit). X_g^d uses the matched positions S_cd @ x_des.
    """
    w = np.asarray(confidence, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    matched = S_cd @ x_des
    return w @ x_cur, w @ matched


def use_hybrid(xg_cur_patches: np.ndarray, xg_des_patches: np.ndarray, n_patches: int) -> bool:
    """The paper's switch: hybrid while |X_g^c - X_g^d| > 0.1 sqrt(N16) (patch units)."""
    return bool(np.linalg.norm(np.asarray(xg_cur_patches) - np.asarray(xg_des_patches)) > 0.1 * np.sqrt(n_patches))


def point_interaction_matrix(x: float, y: float, Z: float) -> np.ndarray:
    """L (2 x 6) of a normalised image point (x, y) at depth Z (metres): x_dot = L v."""
    return np.array(
        [
            [-1.0 / Z, 0.0, x / Z, x * y, -(1.0 + x * x), y],
            [0.0, -1.0 / Z, y / Z, 1.0 + y * y, -x * y, -x],
        ]
    )


def so3_right_jacobian_inverse(theta_u: np.ndarray) -> np.ndarray:
    """J_r^-1(phi): d phi = J_r^-1 omega dt when R(phi) moves by R exp([omega dt]x)."""
    phi = np.asarray(theta_u, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    P = skew(phi)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * P + P @ P / 12.0
    c = 1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))
    return np.eye(3) + 0.5 * P + c * P @ P


def hybrid_error(T_des_cur: np.ndarray, xg_cur: np.ndarray, xg_des: np.ndarray) -> np.ndarray:
    """e = [t; x_g^c - x_g^d; (theta u)_z] (6,), gravity centres in normalised coordinates."""
    return np.concatenate(
        [T_des_cur[:3, 3], np.asarray(xg_cur) - np.asarray(xg_des), [rotvec(T_des_cur[:3, :3])[2]]]
    )


def hybrid_jacobian(T_des_cur: np.ndarray, xg_cur: np.ndarray, Z_cur: float) -> np.ndarray:
    """J (6 x 6) with e_dot = J v; ``Z_cur`` is the depth (metres) of the gravity-centre point
    in the current camera."""
    R = T_des_cur[:3, :3]
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:5] = point_interaction_matrix(float(xg_cur[0]), float(xg_cur[1]), Z_cur)
    J[5, 3:] = so3_right_jacobian_inverse(rotvec(R))[2]
    return J


def gravity_depth_current(T_des_cur: np.ndarray, xg_des: np.ndarray, Z_des: float) -> float:
    """Depth in the current camera of the point seen at ``xg_des`` at depth ``Z_des`` in the
    desired camera (the estimate the law uses for Z)."""
    P_d = Z_des * np.array([xg_des[0], xg_des[1], 1.0])
    R, t = T_des_cur[:3, :3], T_des_cur[:3, 3]
    return float((R.T @ (P_d - t))[2])


def hybrid_velocity(
    T_des_cur: np.ndarray,
    xg_cur: np.ndarray,
    xg_des: np.ndarray,
    Z_des: float,
    gain: float = 1.0,
) -> np.ndarray:
    """v = -lambda J^-1 e. ``Z_des`` is the depth of the gravity-centre point in the desired
    view (d* in metres, or 1 in the unit world). Where J is singular or the point would be
    behind the camera, the least-squares solution (or PBVS on the translation rows) is used."""
    e = hybrid_error(T_des_cur, xg_cur, xg_des)
    Z = gravity_depth_current(T_des_cur, xg_des, Z_des)
    if not Z > 1e-6:
        Z = Z_des
    J = hybrid_jacobian(T_des_cur, xg_cur, Z)
    try:
        v = -gain * np.linalg.solve(J, e)
    except np.linalg.LinAlgError:
        v = -gain * np.linalg.lstsq(J, e, rcond=None)[0]
    if not np.all(np.isfinite(v)):
        v = np.zeros(6)
    return v
