"""Oracles: PBVS on the true pose, the hybrid law on the true pose, and a perfect
*canonical-camera* policy.

:class:`HybridOracle` runs the paper's hybrid (2.5-D) law on the true pose with the gravity
centres of the scene points visible in the current image: the mechanism of Table I row 7
(hybrid vs PBVS only) without estimation errors.

:class:`CanonicalOracle` answers what a perfectly trained CNSv2 network would: the network is
trained on images of the canonical camera K_can in the unit world, so whatever the real camera
is, it reads the pixels as if K_can had taken them. The oracle cheats on the correspondences
only: at ``reset`` it back-projects a grid of desired-image pixels with the privileged desired
depth (surface points of the objects and the ground); each step it projects those points into
the current image with the REAL camera and true poses (points behind the camera or outside
the image are dropped), interprets both pixel sets with K_can, places the desired points at
their depths divided by d* (the unit world) and solves the rigid motion that best explains the
current pixels (PnP, ``cv2.SOLVEPNP_SQPNP`` then Levenberg-Marquardt refinement). That
canonical pose gives the normalised velocity (PBVS, gain 1), which is then

- ``aware``: denormalised with the real K and d* (``denormalize_velocity(..., focal_aware=True)``);
- ``unaware``: used as it is, i.e. d* = 1 and no focal correction (the paper's rows 5-6).

With K_real = K_can the canonical pose is the true one divided by d*, so the aware oracle is
PBVS on the true pose; under a focal change it reproduces the mechanism of Table I rows 3-6.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnsdata.geometry import (Intrinsics, denormalize_velocity, hybrid_velocity, invert_pose, make_pose,
                              pbvs_velocity, relative_pose, use_hybrid)
from cnsdata.control.policy import Observation, PBVSOracle

__all__ = ["CanonicalOracle", "HybridOracle", "PBVSOracle"]


def canonical_like(K: Intrinsics) -> Intrinsics:
    """The same-field-of-view canonical camera at K's image size (f = width, centred)."""
    return Intrinsics(float(K.width), float(K.width), K.width / 2.0, K.height / 2.0, K.width, K.height)


class _GridPoints:
    """Scene surface points from a grid of desired pixels and the desired depth (privileged)."""

    grid = 24

    def _init_points(self, obs: Observation) -> None:
        depth = getattr(obs, "desired_depth", None)
        if depth is None or obs.T_world_des is None:
            raise ValueError(f"{self.name} needs the desired depth and the true poses (privileged)")
        H, W = depth.shape
        us = (np.arange(self.grid) + 0.5) * W / self.grid
        vs = (np.arange(self.grid) + 0.5) * H / self.grid
        uu, vv = np.meshgrid(us, vs)
        Z = depth[vv.astype(int).ravel(), uu.astype(int).ravel()].astype(np.float64)
        keep = Z > 0
        p = np.stack([uu.ravel(), vv.ravel()], axis=1)[keep]
        x = obs.K.normalized(p)
        P_des = np.concatenate([x, np.ones((len(x), 1))], axis=1) * Z[keep, None]
        self._P_world = P_des @ obs.T_world_des[:3, :3].T + obs.T_world_des[:3, 3]
        self._p_des, self._Z_des = p, Z[keep]

    def _visible(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(mask of the points inside the current image, their current pixels [N, 2])."""
        K = obs.K
        T_cur_world = invert_pose(obs.T_world_cur)
        P_c = self._P_world @ T_cur_world[:3, :3].T + T_cur_world[:3, 3]
        front = P_c[:, 2] > 1e-9
        p_c = np.full((len(P_c), 2), -1.0)
        p_c[front] = K.project(P_c[front])
        inside = front & (p_c[:, 0] >= 0) & (p_c[:, 0] < K.width) & (p_c[:, 1] >= 0) & (p_c[:, 1] < K.height)
        return inside, p_c


class HybridOracle(_GridPoints):
    """The paper's hybrid (2.5-D) law on the true pose, with gravity centres of the scene points
    visible in the current image (and their desired positions), switching to PBVS when the
    centres are within 0.1 sqrt(N16) patches (N16 = (W / 16) (H / 16)): what the neural policy's
    hybrid option does with perfect estimates (Table I row 7's mechanism, against
    ``pbvs-oracle``)."""

    uses_images = False
    name = "hybrid-oracle"

    def __init__(self):
        self.last_failed = False
        self.last_hybrid = False

    def reset(self, obs: Observation) -> None:
        self._init_points(obs)

    def act(self, obs: Observation) -> np.ndarray:
        T = relative_pose(obs.T_world_des, obs.T_world_cur)
        inside, p_c = self._visible(obs)
        self.last_hybrid = False
        if inside.sum() == 0:
            return pbvs_velocity(T)
        xg_c_px, xg_d_px = p_c[inside].mean(axis=0), self._p_des[inside].mean(axis=0)
        n16 = (obs.K.width // 16) * (obs.K.height // 16)
        if not use_hybrid(xg_c_px / 16.0, xg_d_px / 16.0, n16):
            return pbvs_velocity(T)
        self.last_hybrid = True
        xn = obs.K.normalized(np.stack([xg_c_px, xg_d_px]))
        return hybrid_velocity(T, xn[0], xn[1], Z_des=obs.d_star)


class CanonicalOracle(_GridPoints):
    """A perfect canonical-camera policy (see the module docstring)."""

    uses_images = False

    def __init__(self, aware: bool = True, grid: int = 24, min_points: int = 6):
        self.aware, self.grid, self.min_points = aware, grid, min_points
        self.name = "canonical-oracle" if aware else "canonical-oracle-unaware"
        self.last_failed = False
        self._P_world = self._p_des = self._Z_des = None

    def reset(self, obs: Observation) -> None:
        self._init_points(obs)
        self.last_failed = False

    def canonical_pose(self, obs: Observation) -> np.ndarray | None:
        """``T_des_cur`` in the canonical unit world, or None with too few visible points."""
        K = obs.K
        inside, p_c = self._visible(obs)
        if inside.sum() < self.min_points:
            return None
        K_can = canonical_like(K)
        x_c = K_can.normalized(p_c[inside])
        x_d = K_can.normalized(self._p_des[inside])
        X = np.concatenate([x_d, np.ones((len(x_d), 1))], axis=1) * (self._Z_des[inside, None] / obs.d_star)
        ok = False
        for flags in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP):  # SQPnP asserts on some near-degenerate sets
            try:
                ok, rvec, tvec = cv2.solvePnP(X, x_c, np.eye(3), None, flags=flags)
            except cv2.error:
                ok = False
            if ok:
                break
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(X, x_c, np.eye(3), None, rvec, tvec)
        R_cur_des, _ = cv2.Rodrigues(rvec)
        return invert_pose(make_pose(R_cur_des, tvec.ravel()))

    def act(self, obs: Observation) -> np.ndarray:
        self.last_failed = False
        T = self.canonical_pose(obs)
        if T is None:
            self.last_failed = True
            return np.zeros(6)
        v_norm = pbvs_velocity(T)
        if not self.aware:
            return v_norm
        return denormalize_velocity(v_norm, obs.K, obs.d_star, K_canonical=canonical_like(obs.K), focal_aware=True)
