"""The closed loop: render, ask the policy, integrate the camera, until a stop rule fires.

Per step k (k = 0, 1, ...): the current image is rendered at the current pose (with the
current-image light), the policy returns v (gain 1), the camera moves by
``integrate_velocity(T, gain * v, dt)`` (the stepper :class:`cnsdata.control.servo.ServoCamera`,
which DAgger collection drives too). Stop rules, checked in this order:

- ``converged``: the policy's unit-world speed sqrt(|nu / d*|^2 + |omega|^2) stayed below
  ``loop.stop_velocity`` for ``loop.stop_patience`` consecutive steps (the predecessor also stops
  when the policy's output is small); the camera does not move on the last of those steps;
- ``below_ground``: the camera centre went under the ground plane (z < 0);
- ``diverged``: the translation error exceeds ``loop.diverge_ratio`` times d* (the camera
  flew away; a failure);
- ``lost``: the policy had no estimate (returned zero) for ``loop.lost_patience`` steps in a
  row; the camera stands still, so nothing would change any more (a failure);
- ``max_steps``: ``loop.max_steps`` policy calls.

The scene leaving the view is no stop rule (as in the predecessor's benchmark): an image
policy that loses it fails through its own estimates (``lost``, ``diverged`` or the step
limit), while the oracles, which read no image, are unaffected; the steps with the scene centre
outside the current image are counted (``out_of_view_steps``).

Success is judged on the final pose whatever stopped the episode, except that diverging or
going under the ground is a failure: translation error below ``success_translation``
times d* and rotation error below ``success_rotation_deg``. Only ``policy.act`` is timed (the
policy's frames per second). Policies that read no image (``uses_images = False``: the
oracles) skip the per-step render, which changes nothing they compute.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cnsdata.control.policy import Observation
from cnsdata.control.servo import ServoCamera
from cnsdata.geometry import pbvs_velocity, pose_errors, relative_pose
from cnsdata.sim.sampling import center_in_view

from .bench import Episode, LoopConfig

STOP_REASONS = ("converged", "max_steps", "lost", "diverged", "below_ground")


@dataclass
class BenchObservation(Observation):
    """An :class:`Observation` with the privileged desired-view depth (metres, 0 where empty)
    that the correspondence oracle reads; other policies ignore it."""

    desired_depth: np.ndarray | None = None
    current_depth: np.ndarray | None = None
    """Only for policies with ``needs_depth`` (the controller-alone diagnostic)."""


@dataclass
class EpisodeResult:
    """One episode's outcome and its per-step trajectory."""

    index: int
    scene_id: str
    d_star: float
    success: bool
    stop_reason: str
    steps: int
    """Policy calls made."""
    te_mm: float
    """Final translation error, millimetres."""
    re_deg: float
    """Final rotation error, degrees."""
    initial_te_mm: float
    initial_re_deg: float
    act_seconds: float
    """Total time inside policy.act."""
    failed_steps: int = 0
    """Steps where the policy had no estimate (e.g. too few matches) and returned zero."""
    out_of_view_steps: int = 0
    """Steps that ended with the scene centre outside the current image."""
    positions: np.ndarray = field(default=None, repr=False)
    """[steps + 1, 3] camera centres in the world, metres (initial first)."""
    errors: np.ndarray = field(default=None, repr=False)
    """[steps + 1, 2] translation (mm) and rotation (deg) errors."""
    velocities: np.ndarray = field(default=None, repr=False)
    """[steps, 6] policy outputs (gain 1)."""
    expert: np.ndarray = field(default=None, repr=False)
    """[steps, 6] what PBVS on the true pose would have commanded at each step (gain 1): the
    label the policy is trained towards, for per-step diagnostics."""
    confidence: np.ndarray = field(default=None, repr=False)
    """[steps] the policy's own confidence in each step's estimate, where it reports one
    (``last_confidence``: a neural policy's mean coarse-match confidence), NaN elsewhere: what
    a gate such as ``--unsure-confidence`` reads, so such a rule can be replayed offline."""

    @property
    def path_ratio(self) -> float:
        """Length of the camera path over the initial distance to the goal (1: a straight line)."""
        length = float(np.sum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1)))
        return length / max(self.initial_te_mm / 1e3, 1e-12)

    def record(self) -> dict:
        """The JSON record (no trajectory)."""
        return {"path_ratio": self.path_ratio, "index": self.index, "scene_id": self.scene_id, "d_star": self.d_star, "success": self.success,
                "stop_reason": self.stop_reason, "steps": self.steps, "te_mm": self.te_mm, "re_deg": self.re_deg,
                "initial_te_mm": self.initial_te_mm, "initial_re_deg": self.initial_re_deg,
                "act_seconds": self.act_seconds, "failed_steps": self.failed_steps,
                "out_of_view_steps": self.out_of_view_steps, **self._diagnostics()}

    def _diagnostics(self) -> dict:
        """First-step cosine to the expert, the policy's least unit-world speed and its
        :func:`speed_ratio` (None when there is no step, or no step to read)."""
        if self.expert is None or not len(self.expert):
            return {"first_cosine": None, "min_speed": None, "speed_ratio": None}
        d = step_diagnostics(self)
        c = d["cosine"][0]
        return {"first_cosine": None if not np.isfinite(c) else float(c), "min_speed": float(np.min(d["speed"])),
                "speed_ratio": speed_ratio(d)}


SPEED_RATIO_COSINE = 0.9
"""The steps :func:`speed_ratio` reads: those whose command points within about 25 deg of the
expert's (cosine at least this)."""


def speed_ratio(diagnostics: dict) -> float | None:
    """How fast the policy closes where it heads the right way: the median, over the steps
    whose cosine to the expert is at least :data:`SPEED_RATIO_COSINE`, of its unit-world speed
    over the expert's (1: PBVS of the true pose; 0.25: four times slower), from
    :func:`step_diagnostics`; None where no step qualifies. A policy trained on sampled pairs
    can command the right direction at a fraction of the expert's speed along its own
    trajectories, where the remaining error hides in the image (docs/notebook.md, 2026-12-24)."""
    cos, nv, ne = diagnostics["cosine"], diagnostics["speed"], diagnostics["expert_speed"]
    keep = (cos >= SPEED_RATIO_COSINE) & (ne > 0)  # NaN cosines compare False
    if not keep.any():
        return None
    return float(np.median(nv[keep] / ne[keep]))


def unit_world(v: np.ndarray, d_star: float) -> np.ndarray:
    """[..., 6] velocities with the linear part divided by d* (the labels' unit world)."""
    v = np.asarray(v, dtype=np.float64)
    return np.concatenate([v[..., :3] / d_star, v[..., 3:]], axis=-1)


def step_diagnostics(result: "EpisodeResult") -> dict:
    """Per-step agreement of the policy with the expert along its own trajectory:
    ``cosine`` [steps] between the two unit-world velocities (NaN where either is zero), and
    ``speed`` / ``expert_speed`` [steps], their unit-world norms."""
    v, e = unit_world(result.velocities, result.d_star), unit_world(result.expert, result.d_star)
    nv, ne = np.linalg.norm(v, axis=-1), np.linalg.norm(e, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where((nv > 0) & (ne > 0), np.sum(v * e, axis=-1) / (nv * ne), np.nan)
    return {"cosine": cos, "speed": nv, "expert_speed": ne}


def unit_speed(v: np.ndarray, d_star: float) -> float:
    """sqrt(|nu / d*|^2 + |omega|^2): the stop rule's scale-free speed."""
    return float(np.linalg.norm(unit_world(v, d_star)))


def is_success(te_m: float, re_deg: float, d_star: float, loop: LoopConfig) -> bool:
    return bool(te_m < loop.success_translation * d_star and re_deg < loop.success_rotation_deg)


def run_episode(policy, episode: Episode, renderer, loop: LoopConfig, catalogs: dict | None = None) -> EpisodeResult:
    """Run one episode with ``policy`` (reset first) and ``renderer`` (any size equal to K's)."""
    spec, K, d_star = episode.spec, episode.K, episode.d_star
    T_des = episode.T_world_des
    renderer.load_scene(spec, catalogs)
    uses_images = getattr(policy, "uses_images", True)
    needs_depth = bool(getattr(policy, "needs_depth", False))
    des = renderer.render(T_des, K, spec.light_for("desired"), depth=True)
    camera = ServoCamera(renderer, spec, K, episode.T_world_cur, loop.gain, loop.dt)
    T = camera.T
    cur = camera.view(depth=needs_depth)
    obs = BenchObservation(cur.rgb, des.rgb, K, d_star, T.copy(), T_des.copy(), desired_depth=des.depth,
                           current_depth=cur.depth)
    policy.reset(obs)

    positions, errors, velocities, expert, confidence = [T[:3, 3].copy()], [], [], [], []
    te, re = pose_errors(T_des, T)
    errors.append((te * 1e3, re))
    initial = (te * 1e3, re)
    act_s, calm, failed, lost, unseen, reason = 0.0, 0, 0, 0, 0, "max_steps"
    for step in range(loop.max_steps):
        if step > 0 and uses_images:
            cur = camera.view(depth=needs_depth)
            obs.current_rgb, obs.current_depth = cur.rgb, cur.depth
        obs.T_world_cur = T.copy()
        t0 = time.perf_counter()
        v = policy.act(obs)
        act_s += time.perf_counter() - t0
        v = np.asarray(v, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(v)):
            v = np.zeros(6)
        no_estimate = bool(getattr(policy, "last_failed", False))
        failed += no_estimate
        lost = lost + 1 if no_estimate else 0
        velocities.append(v)
        expert.append(pbvs_velocity(relative_pose(T_des, T)))
        c = getattr(policy, "last_confidence", None)
        confidence.append(np.nan if c is None else float(c))
        # A policy without an estimate (zero velocity) has not converged.
        calm = calm + 1 if (not no_estimate and unit_speed(v, d_star) < loop.stop_velocity) else 0
        if calm >= loop.stop_patience:
            reason = "converged"
            positions.append(T[:3, 3].copy())
            errors.append(errors[-1])
            break
        if lost >= loop.lost_patience:
            reason = "lost"
            positions.append(T[:3, 3].copy())
            errors.append(errors[-1])
            break
        T = camera.move(v)
        positions.append(T[:3, 3].copy())
        te, re = pose_errors(T_des, T)
        errors.append((te * 1e3, re))
        if T[2, 3] < 0.0:
            reason = "below_ground"
            break
        if te > loop.diverge_ratio * d_star:
            reason = "diverged"
            break
        unseen += not center_in_view(T, K, spec.center)
    te_mm, re_deg = errors[-1]
    ok = reason in ("converged", "max_steps", "lost") and is_success(te_mm / 1e3, re_deg, d_star, loop)
    return EpisodeResult(episode.index, spec.scene_id, d_star, ok, reason, len(velocities), float(te_mm),
                         float(re_deg), float(initial[0]), float(initial[1]), act_s, failed,
                         unseen, np.array(positions), np.array(errors), np.array(velocities).reshape(-1, 6),
                         np.array(expert).reshape(-1, 6), np.array(confidence, dtype=np.float64))
