"""The one interface for everything that acts: (current image, desired image, K, d*) -> velocity.

The closed-loop benchmark, the DAgger collector and the demo talk to policies only through
:class:`Policy`. A policy returns the camera velocity [nu (m/s); omega (rad/s)] in the current
camera frame for gain 1; the loop multiplies by its own gain. Neural policies (cnstrain) and
classical baselines implement the same two methods; :class:`PBVSOracle` is the expert that
labels data and the ceiling of the benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..geometry import Intrinsics, pbvs_velocity, relative_pose


@dataclass
class Observation:
    """What a policy sees at one step.

    Images are uint8 RGB arrays [H, W, 3]. ``d_star`` is the scene scale in metres (the depth of
    the scene in the desired view). The poses are privileged information, present in
    simulation only, and used by oracles alone.
    """

    current_rgb: np.ndarray
    desired_rgb: np.ndarray
    K: Intrinsics
    d_star: float
    T_world_cur: np.ndarray | None = None
    T_world_des: np.ndarray | None = None


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, obs: Observation) -> None:
        """Start an episode (a policy may cache what it computes from the desired image)."""

    def act(self, obs: Observation) -> np.ndarray:
        """Camera velocity (6,) for gain 1."""


class PBVSOracle:
    """PBVS on the true relative pose (needs the privileged poses): the benchmark's ceiling
    and the expert whose velocities label DAgger states."""

    name = "pbvs-oracle"
    uses_images = False
    """It reads the privileged poses only: closed loops may skip rendering for it."""

    def reset(self, obs: Observation) -> None:
        pass

    def act(self, obs: Observation) -> np.ndarray:
        if obs.T_world_cur is None or obs.T_world_des is None:
            raise ValueError("pbvs-oracle needs the true camera poses in the observation")
        return pbvs_velocity(relative_pose(obs.T_world_des, obs.T_world_cur))
