"""What a plane's homography between two views says about the cameras' distances to the plane.

For points on a plane with unit normal n in the current camera frame and distance d_c from the
current camera (n^T X_c = d_c for every plane point X_c, n pointing from the camera towards the
plane), and the pose X_d = R X_c + t of the desired camera, the normalised image points map as

    m_d ~ G m_c,    G = R + t n^T / d_c        (G = K_d^-1 H K_c for the pixel homography H).

G is known only up to scale from images; scaled so that its middle singular value is 1 and the
principal ray keeps a positive depth, it is exactly R + t n^T / d_c, and

    det G = 1 + n^T R^T t / d_c = d_d / d_c,

d_d the desired camera's distance to the plane ((R n)^T X_d = d_c + n^T R^T t). So one
homography gives the ratio d_c / d_d of the two cameras' heights above a ground plane with no
depth, no scale and no decomposition; the normal n needs the decomposition, which leaves two
physically possible solutions (Malis and Vargas, 2007). Both are returned.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class PlaneView(NamedTuple):
    """The plane seen from the current camera, from a homography (:func:`plane_from_homography`)."""

    height_ratio: float
    """d_c / d_d: the current camera's distance to the plane over the desired camera's."""
    normals: np.ndarray
    """[M, 3] (M = 1 or 2) the unit normals in the current camera frame, pointing from the
    camera to the plane, of the decompositions that keep the plane in front of both cameras."""


def euclidean_homography(H: np.ndarray, K_cur: np.ndarray, K_des: np.ndarray) -> np.ndarray | None:
    """The pixel homography ``H`` (desired pixels ~ H current pixels, 3 x 3, any scale) as
    G = R + t n^T / d_c: K_des^-1 H K_cur scaled to middle singular value 1 with the sign that
    gives the principal ray a positive depth in the desired camera. None if degenerate."""
    G = np.linalg.inv(K_des) @ np.asarray(H, np.float64) @ K_cur
    if not np.isfinite(G).all():
        return None
    s = np.linalg.svd(G, compute_uv=False)
    if s[1] <= 1e-12:
        return None
    G = G / s[1]
    return -G if (G @ np.array([0.0, 0.0, 1.0]))[2] < 0 else G


def plane_from_homography(H: np.ndarray, K_cur: np.ndarray, K_des: np.ndarray | None = None) -> PlaneView | None:
    """The plane that induces the pixel homography ``H`` (desired ~ H current; pixel
    convention of ``K_cur`` / ``K_des`` [3, 3], the desired camera's ``K_cur`` if None), seen
    from the current camera: the height ratio d_c / d_d and the candidate normals. None where
    H is degenerate, or maps the principal ray behind a camera (no plane in front of both)."""
    import cv2

    K_des = K_cur if K_des is None else K_des
    G = euclidean_homography(H, K_cur, K_des)
    if G is None:
        return None
    det = float(np.linalg.det(G))
    if not det > 1e-9:  # d_d / d_c must be positive: the plane lies in front of both cameras
        return None
    # the decomposition of G itself (identity intrinsics): rotations, t / d_c and normals
    _, rotations, _, normals = cv2.decomposeHomographyMat(G, np.eye(3))
    rays = np.array([[0.0, 0.0, 1.0], [0.2, 0.2, 1.0], [-0.2, 0.2, 1.0], [0.2, -0.2, 1.0], [-0.2, -0.2, 1.0]])
    keep = []
    for R, n in zip(rotations, normals):
        n = n.reshape(3) / np.linalg.norm(n)
        # in front of the current camera (n^T m > 0 on the image) and of the desired one ((R n)^T (G m) > 0)
        if (rays @ n > 0).all() and ((rays @ G.T) @ (R @ n) > 0).all():
            if not any(np.allclose(n, k, atol=1e-6) for k in keep):
                keep.append(n)
    if not keep:
        return None
    return PlaneView(1.0 / det, np.stack(keep))
