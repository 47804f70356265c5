"""Velocity denormalisation: from the canonical unit world to a real camera and scene.

The policy is trained in the *unit world* (the desired camera sees the scene at depth 1) with
the *canonical camera* K_can (the paper's f = 512, c = 256 at 512 px, or its same field of
view version at the model's resolution). At run time the camera is K_real and the scene scale
is d* (metres). Denormalisation (paper, section "Velocity Denormalization"):

1. recover the canonical relative pose from the predicted velocity (inverse PBVS);
2. focal: find the pose that explains, under K_real, the pixel correspondences the canonical
   pose predicts under K_can. With M = K_real^-1 K_can mapping canonical to real normalised
   coordinates (M = diag(1/s, 1/s, 1) for a focal ratio s and centred principal points), the
   essential matrix becomes E_real = M^-T [t]x R M^-1 (the paper's S^T [t]x R S, S = M^-1). It
   is decomposed by SVD and the one of the four (R, t) solutions with the most points in front
   of both cameras is kept. A focal change is not a rigid motion, so E_real is not exactly an
   essential matrix and the result is an approximation (measured in the tests: it explains the
   real correspondences several times better than the canonical pose does);
3. the translation's norm, which E cannot fix, is chosen so that the median depth of the
   correspondences in the desired frame stays 1: the unit world is kept, then scaled by d*;
4. PBVS again.

The correspondences are synthetic: a 5 x 5 grid of canonical image points at depths 0.8, 1 and
1.25 in front of the desired camera, moved by the canonical pose. An alternative route solves PnP
on those points, back-projected at their depths (``method="pnp"``).

Degenerate cases, which never produce NaN:
- no translation (|t| < 1e-9 in the unit world): E vanishes and only the homography
  x_d ~ M R M^-1 x_c remains; its nearest rotation (SVD) is returned with t = 0;
- fewer than 6 grid points in front of the current camera (motions far outside any trained
  range): the canonical pose is returned unchanged.
"""

from __future__ import annotations

import numpy as np

from .intrinsics import CANONICAL_SIZE, Intrinsics
from .pbvs import inverse_pbvs, pbvs_velocity
from .se3 import invert_pose, make_pose, skew

TRANSLATION_EPS = 1e-9
GRID_EXTENT = 0.4
"""Half-width of the synthetic grid in canonical normalised coordinates (the canonical field
of view spans +-0.5)."""


def _nearest_rotation(A: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(A)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


GRID_DEPTHS = (0.8, 1.0, 1.25)
"""Depths of the synthetic grid layers in the unit world (the scene is around depth 1)."""


def canonical_correspondences(T_des_cur: np.ndarray, n: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised coordinates [N, 2] of grid points in the current and desired canonical views,
    and their depths [N] in the desired frame.

    The points form an n x n grid over the canonical view, repeated at the depths
    :data:`GRID_DEPTHS` of the desired frame (several depths, so the rigid fit is not the
    degenerate planar case); those that fall behind the current camera are dropped.
    """
    g = np.linspace(-GRID_EXTENT, GRID_EXTENT, n)
    gx, gy = np.meshgrid(g, g)
    layers = [np.stack([gx.ravel() * z, gy.ravel() * z, np.full(n * n, z)], axis=1) for z in GRID_DEPTHS]
    P_d = np.concatenate(layers)
    T_cur_des = invert_pose(T_des_cur)
    P_c = P_d @ T_cur_des[:3, :3].T + T_cur_des[:3, 3]
    keep = P_c[:, 2] > 1e-6
    return P_c[keep, :2] / P_c[keep, 2:], P_d[keep, :2] / P_d[keep, 2:], P_d[keep, 2]


def _apply(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    h = np.concatenate([x, np.ones((len(x), 1))], axis=1) @ M.T
    return h[:, :2] / h[:, 2:]


def triangulate_depths(R: np.ndarray, t: np.ndarray, x_c: np.ndarray, x_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (Z_c, Z_d) of correspondences under ``T_des_cur = (R, t)``, by least squares.

    Solves Z_d x_d = Z_c R x_c + t for each pair (homogeneous x), all pairs at once through
    their 2 x 2 normal equations.
    """
    n = len(x_c)
    a = np.concatenate([x_c, np.ones((n, 1))], axis=1) @ R.T  # R x_c, [N, 3]
    b = np.concatenate([x_d, np.ones((n, 1))], axis=1)  # x_d, [N, 3]
    A = np.stack([a, -b], axis=2)  # [N, 3, 2]
    AtA = np.einsum("nki,nkj->nij", A, A)
    Atb = np.einsum("nki,k->ni", A, -t)
    det = AtA[:, 0, 0] * AtA[:, 1, 1] - AtA[:, 0, 1] * AtA[:, 1, 0]
    ok = np.abs(det) > 1e-300
    z = np.zeros((n, 2))
    if np.any(ok):
        z[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    return z[:, 0], z[:, 1]


def decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R, unit t) solutions of an essential matrix (Hartley & Zisserman, 9.6.2)."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    u3 = U[:, 2]
    return [(U @ W @ Vt, u3), (U @ W @ Vt, -u3), (U @ W.T @ Vt, u3), (U @ W.T @ Vt, -u3)]


def _pose_from_essential(E: np.ndarray, x_c: np.ndarray, x_d: np.ndarray) -> np.ndarray:
    best, best_count = None, -1
    for R, t in decompose_essential(E):
        Zc, Zd = triangulate_depths(R, t, x_c, x_d)
        count = int(np.sum((Zc > 0) & (Zd > 0)))
        if count > best_count:
            best, best_count = (R, t, Zd), count
    R, t, Zd = best
    # Unit world: the median depth of the points seen from the desired camera is 1.
    scale = 1.0 / np.median(Zd[Zd > 0]) if np.any(Zd > 0) else 0.0
    return make_pose(R, t * scale)


def _pose_from_pnp(x_c: np.ndarray, x_d: np.ndarray, Z_d: np.ndarray) -> np.ndarray:
    import cv2

    # Back-project the desired points at their unit-world depths.
    P_d = np.concatenate([x_d, np.ones((len(x_d), 1))], axis=1) * Z_d[:, None]
    ok, rvec, tvec = cv2.solvePnP(
        P_d.astype(np.float64), x_c.astype(np.float64), np.eye(3), None, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise RuntimeError("solvePnP failed on the canonical grid")
    R_cur_des, _ = cv2.Rodrigues(rvec)
    return invert_pose(make_pose(R_cur_des, tvec.ravel()))


def adapt_pose_to_camera(
    T_des_cur: np.ndarray, K_from: Intrinsics, K_to: Intrinsics, method: str = "essential"
) -> np.ndarray:
    """The unit-world pose that explains under ``K_to`` the pixels ``T_des_cur`` predicts under
    ``K_from``. ``K_to`` is first resized to ``K_from``'s image size (the policy resizes images
    the same way). Canonical -> real is denormalisation; real -> canonical makes labels."""
    K_to = K_to.scaled(K_from.width, K_from.height)
    M = np.linalg.inv(K_to.K) @ K_from.K
    t = T_des_cur[:3, 3]
    if np.linalg.norm(t) < TRANSLATION_EPS:
        return make_pose(_nearest_rotation(M @ T_des_cur[:3, :3] @ np.linalg.inv(M)), np.zeros(3))
    x_c, x_d, Z_d = canonical_correspondences(T_des_cur)
    if len(x_c) < 6:
        return T_des_cur.copy()
    x_c, x_d = _apply(M, x_c), _apply(M, x_d)
    if method == "essential":
        Minv = np.linalg.inv(M)
        E = Minv.T @ skew(t) @ T_des_cur[:3, :3] @ Minv
        return _pose_from_essential(E, x_c, x_d)
    if method == "pnp":
        return _pose_from_pnp(x_c, x_d, Z_d)
    raise ValueError(f"unknown denormalisation method {method!r} (essential or pnp)")


def denormalize_velocity(
    v_norm: np.ndarray,
    K_real: Intrinsics,
    d_star: float,
    K_canonical: Intrinsics | None = None,
    method: str = "essential",
    focal_aware: bool = True,
) -> np.ndarray:
    """Real camera velocity [nu (m/s); omega (rad/s)] from a normalised one (gain 1).

    ``d_star`` is the scene scale in metres (the depth of the scene in the desired view);
    ``K_canonical`` defaults to the canonical camera at ``K_real``'s width. With
    ``focal_aware=False`` only the scene scale is applied (the paper's "unaware" rows).
    """
    if not d_star > 0:
        raise ValueError(f"d* must be positive, got {d_star}")
    if K_canonical is None:
        K_canonical = Intrinsics.canonical(K_real.width)
    T = inverse_pbvs(v_norm)
    if focal_aware:
        T = adapt_pose_to_camera(T, K_canonical, K_real, method)
    T[:3, 3] *= d_star
    return pbvs_velocity(T)


def normalized_label(
    T_des_cur: np.ndarray,
    d_star: float,
    K_real: Intrinsics | None = None,
    K_canonical: Intrinsics | None = None,
) -> np.ndarray:
    """The training label: PBVS (gain 1) of the true relative pose in the unit world, as the
    canonical camera would see it. With ``K_real`` None the images came from the canonical
    camera and no focal change is applied."""
    T = T_des_cur.copy()
    T[:3, 3] /= d_star
    if K_real is not None:
        K_canonical = K_canonical or Intrinsics.canonical(CANONICAL_SIZE)
        K_can_grid = K_canonical.scaled(K_real.width, K_real.height)
        if not np.allclose(K_can_grid.K, K_real.K, rtol=0, atol=1e-9):
            T = adapt_pose_to_camera(T, K_real, K_canonical)
    return pbvs_velocity(T)
