"""The closed-loop stepper: render the current view, move the camera by ``gain * v`` over dt.

Both closed loops drive a camera through :class:`ServoCamera`: the benchmark's
(``cnstrain.evaluate.loop``) and DAgger collection's (``cnstrain.dagger``). They differ in what
velocity they command and when they stop, not in how the camera sees and moves.
:data:`GAIN` and :data:`DT` are the loop's defaults, read by the benchmark's ``LoopConfig``
and by the ``[dagger]`` table of data recipes.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Intrinsics, integrate_velocity

GAIN = 2.0
"""lambda: the loop commands gain * policy velocity."""
DT = 1.0 / 50.0
"""Integration step in seconds."""


class ServoCamera:
    """The moving camera of one closed-loop episode in a scene loaded into ``renderer``.

    ``T`` is the current camera pose (camera-to-world, a fresh array after each move);
    :meth:`view` renders it with the scene's current-image light, :meth:`move` integrates a
    velocity (the policy's, gain 1) for one step."""

    def __init__(self, renderer, spec, K: Intrinsics, T_world_cur: np.ndarray, gain: float = GAIN, dt: float = DT):
        self.renderer, self.K, self.gain, self.dt = renderer, K, gain, dt
        self.light = spec.light_for("current")
        self.T = np.array(T_world_cur, dtype=np.float64)

    def view(self, depth: bool = False):
        """The RenderOutput at the current pose."""
        return self.renderer.render(self.T, self.K, self.light, depth=depth)

    def move(self, v: np.ndarray) -> np.ndarray:
        """Integrate ``gain * v`` over dt from the current pose; returns the new pose."""
        self.T = integrate_velocity(self.T, self.gain * np.asarray(v, dtype=np.float64), self.dt)
        return self.T
