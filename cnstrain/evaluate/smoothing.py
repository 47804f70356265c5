"""Kalman smoothing of a policy's commanded velocity (filterpy).

Each of the six velocity components is a constant-velocity process (state: the component and
its rate), ``Q = Q_discrete_white_noise(2, dt, q)`` per component and measurement noise ``r``
on the component. The filter runs in the unit world (nu / d*, omega), so one (q, r) pair suits
every scene scale, and it is re-initialised at the first step of each episode. A step on which
the wrapped policy has no estimate (``last_failed``) commands zero, not the filter's
extrapolation, and the filter starts afresh at the next estimate.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.linalg import block_diag

from cnsdata.control.policy import Observation


class KalmanSmoothed:
    """Wraps any policy; ``act`` returns the filtered velocity."""

    def __init__(self, policy, dt: float = 1.0 / 50.0, q: float = 1.0, r: float = 1e-3):
        self.policy, self.dt, self.q, self.r = policy, dt, q, r
        self.name = f"{policy.name}+kalman"
        self.uses_images = getattr(policy, "uses_images", True)
        self.kf: KalmanFilter | None = None

    @property
    def last_failed(self) -> bool:
        return bool(getattr(self.policy, "last_failed", False))

    @property
    def last_confidence(self) -> float | None:
        return getattr(self.policy, "last_confidence", None)

    def _new_filter(self, z: np.ndarray) -> KalmanFilter:
        kf = KalmanFilter(dim_x=12, dim_z=6)
        F1 = np.array([[1.0, self.dt], [0.0, 1.0]])
        kf.F = block_diag(*[F1] * 6)
        kf.H = np.zeros((6, 12))
        kf.H[np.arange(6), 2 * np.arange(6)] = 1.0
        kf.Q = block_diag(*[Q_discrete_white_noise(2, dt=self.dt, var=self.q)] * 6)
        kf.R = np.eye(6) * self.r
        kf.P = np.eye(12) * self.r
        kf.P[1::2, 1::2] *= 1e3  # the rates are unknown at the start
        kf.x = np.zeros((12, 1))
        kf.x[0::2, 0] = z
        return kf

    def reset(self, obs: Observation) -> None:
        self.policy.reset(obs)
        self.kf = None

    def act(self, obs: Observation) -> np.ndarray:
        v = np.asarray(self.policy.act(obs), dtype=np.float64)
        if self.last_failed:
            self.kf = None
            return np.zeros(6)
        z = np.concatenate([v[:3] / obs.d_star, v[3:]])
        if self.kf is None:
            self.kf = self._new_filter(z)
        else:
            self.kf.predict()
            self.kf.update(z)
        u = self.kf.x[0::2, 0]
        return np.concatenate([u[:3] * obs.d_star, u[3:]])
