"""Desired / current camera pose pairs in the upper hemisphere, and the visibility constraint.

Each pose is drawn as in the predecessor's public protocol: radius uniform, elevation uniform
in its sine (so positions are uniform on the spherical zone), azimuth uniform in [-pi, pi)
and independent for the two poses, looking at the scene centre
(:func:`cnsdata.geometry.hemisphere_pose`), then perturbed in the camera frame by
``Rz(rz) @ Ry(ry) @ Rx(rx)`` (right-multiplied; angles uniform in their ranges). Radii are
metres at d* = 1 and are multiplied by the scene scale.

Pose difficulty (recipe keys, all off by default, which is the protocol above):

- *relative* draws: ``relative_azimuth_deg`` puts the current camera's azimuth at the desired
  one's plus a uniform angle, ``relative_elevation_deg`` its elevation at the desired one's plus
  a uniform angle (then clipped to ``current_elevation_deg``), ``relative_radius`` its radius
  at the desired one's times a uniform factor; the current perturbation applies on top. These
  express near, medium and far distributions.
- *offset* draws (``offset_translation`` and ``offset_rotation_deg``, set together): the
  current camera is the desired one moved by a random rigid offset, translation along a
  uniform direction with a length log-uniform in ``offset_translation`` times the desired
  camera's distance to the scene centre, rotation about a uniform axis by an angle
  log-uniform in ``offset_rotation_deg``: the final approach, with offsets reaching well
  inside the success tolerance. The ``current_*`` and ``relative_*`` keys are then unused.

Every draw comes from the pair's generator in a fixed order (desired radius, elevation,
azimuth, rz, ry, rx; then the current camera's), so the default protocol's pairs are the ones
it always drew.

:func:`sample_visible_pair` redraws until the scene centre projects inside both images, in
front of both cameras, each image shows at least a fraction of object pixels (segmentation)
and neither image is blank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import optional_key
from ..errors import UserError
from ..geometry import Intrinsics, hemisphere_pose, invert_pose
from .scene import _check_range


@dataclass(frozen=True)
class PoseConfig:
    """How pose pairs are drawn (recipe section ``[poses]``); defaults are the predecessor's
    benchmark protocol. Radii in metres at d* = 1, angles in degrees."""

    desired_radius: tuple[float, float] = (0.5, 0.9)
    """Distance of the desired camera from the scene centre."""
    desired_elevation_deg: tuple[float, float] = (70.0, 90.0)
    """Elevation of the desired camera above the ground plane (uniform in its sine)."""
    desired_rz_deg: tuple[float, float] = (-15.0, 15.0)
    """In-plane rotation (about the optical axis) added to the desired camera."""
    desired_ry_deg: tuple[float, float] = (-5.0, 5.0)
    """Rotation about the camera's y axis added to the desired camera."""
    desired_rx_deg: tuple[float, float] = (-5.0, 5.0)
    """Rotation about the camera's x axis added to the desired camera."""
    current_radius: tuple[float, float] = (0.5, 0.9)
    """Distance of the current camera from the scene centre."""
    current_elevation_deg: tuple[float, float] = (30.0, 90.0)
    """Elevation of the current camera (uniform in its sine)."""
    current_rz_deg: tuple[float, float] = (-60.0, 60.0)
    """In-plane rotation of the current camera; up to (-180, 180)."""
    current_ry_deg: tuple[float, float] = (-10.0, 10.0)
    """Rotation about the current camera's y axis."""
    current_rx_deg: tuple[float, float] = (-10.0, 10.0)
    """Rotation about the current camera's x axis."""
    relative_azimuth_deg: tuple[float, float] | None = optional_key(None)
    """Current azimuth = desired azimuth + an angle uniform in this range (degrees), instead of
    an independent uniform azimuth."""
    relative_elevation_deg: tuple[float, float] | None = optional_key(None)
    """Current elevation = desired elevation + an angle uniform in this range (degrees),
    clipped to ``current_elevation_deg``, instead of an independent draw."""
    relative_radius: tuple[float, float] | None = optional_key(None)
    """Current radius = desired radius times a factor uniform in this range, instead of an
    independent draw from ``current_radius``."""
    offset_translation: tuple[float, float] | None = optional_key(None)
    """Final-approach draws: length of the current camera's offset from the desired one, as a
    fraction of the desired camera's distance to the scene centre, log-uniform in this range
    (low > 0). Set together with ``offset_rotation_deg``."""
    offset_rotation_deg: tuple[float, float] | None = optional_key(None)
    """Final-approach draws: rotation of the current camera relative to the desired one, about
    a uniform axis, by an angle log-uniform in this range (degrees, low > 0)."""
    min_object_fraction: float = 0.005
    """Least fraction of object pixels (segmentation) in each image of a pair."""
    max_tries: int = 50
    """Draws per pair before giving up with an error."""

    def __post_init__(self):
        for side in ("desired", "current"):
            _check_range(f"{side}_radius", getattr(self, f"{side}_radius"), 1e-6, 1e6)
            _check_range(f"{side}_elevation_deg", getattr(self, f"{side}_elevation_deg"), 0.0, 90.0)
            _check_range(f"{side}_rz_deg", getattr(self, f"{side}_rz_deg"), -180.0, 180.0)
            # |ry| < 90 keeps the Z-Y-X angles of a perturbation unique.
            _check_range(f"{side}_ry_deg", getattr(self, f"{side}_ry_deg"), -89.0, 89.0)
            _check_range(f"{side}_rx_deg", getattr(self, f"{side}_rx_deg"), -180.0, 180.0)
        if self.relative_azimuth_deg is not None:
            _check_range("relative_azimuth_deg", self.relative_azimuth_deg, -180.0, 180.0)
        if self.relative_elevation_deg is not None:
            _check_range("relative_elevation_deg", self.relative_elevation_deg, -90.0, 90.0)
        if self.relative_radius is not None:
            _check_range("relative_radius", self.relative_radius, 1e-3, 1e3)
        if (self.offset_translation is None) != (self.offset_rotation_deg is None):
            raise ValueError("offset_translation and offset_rotation_deg must be set together")
        if self.offset_translation is not None:
            _check_range("offset_translation", self.offset_translation, 1e-6, 10.0)
            _check_range("offset_rotation_deg", self.offset_rotation_deg, 1e-6, 180.0)
        if not (0.0 <= self.min_object_fraction < 1.0):
            raise ValueError(f"min_object_fraction must be in [0, 1), got {self.min_object_fraction}")
        if not (1 <= self.max_tries <= 100000):
            raise ValueError(f"max_tries must be in [1, 100000], got {self.max_tries}")


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _log_uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return math.exp(_uniform(rng, (math.log(r[0]), math.log(r[1]))))


def _sine_uniform_elevation(rng: np.random.Generator, elevation_deg: tuple[float, float]) -> float:
    """Elevation (radians) uniform in its sine over the range (positions uniform on the zone)."""
    s_lo, s_hi = math.sin(math.radians(elevation_deg[0])), math.sin(math.radians(elevation_deg[1]))
    return math.asin(min(1.0, _uniform(rng, (s_lo, s_hi))))


def _perturbed_pose(rng: np.random.Generator, r: float, elevation: float, azimuth: float, center: np.ndarray,
                    rz_deg, ry_deg, rx_deg) -> np.ndarray:
    T = hemisphere_pose(r, elevation, azimuth, center)
    angles = [_uniform(rng, rz_deg), _uniform(rng, ry_deg), _uniform(rng, rx_deg)]
    T[:3, :3] = T[:3, :3] @ euler_zyx(*angles)
    return T


def sample_camera_pose(rng: np.random.Generator, radius: tuple[float, float], elevation_deg: tuple[float, float],
                       rz_deg: tuple[float, float], ry_deg: tuple[float, float], rx_deg: tuple[float, float],
                       center: np.ndarray, scene_scale: float = 1.0) -> np.ndarray:
    """One ``T_world_cam`` (OpenCV frame): hemisphere pose at (radius * d*, elevation,
    azimuth) looking at ``center``, times ``Rz(rz) Ry(ry) Rx(rx)`` in the camera frame."""
    return _sample_spherical(rng, radius, elevation_deg, rz_deg, ry_deg, rx_deg, center, scene_scale)[0]


def _sample_spherical(rng, radius, elevation_deg, rz_deg, ry_deg, rx_deg, center, scene_scale):
    """(T_world_cam, radius in metres, elevation, azimuth in radians) of one independent draw."""
    r = _uniform(rng, radius) * scene_scale
    elevation = _sine_uniform_elevation(rng, elevation_deg)
    azimuth = float(rng.uniform(-math.pi, math.pi))
    return _perturbed_pose(rng, r, elevation, azimuth, center, rz_deg, ry_deg, rx_deg), r, elevation, azimuth


def euler_zyx(rz_deg: float, ry_deg: float, rx_deg: float) -> np.ndarray:
    """``Rz(rz) @ Ry(ry) @ Rx(rx)``: intrinsic Z-Y-X angles in degrees (scipy's "ZYX"), written
    out because scipy's Rotation costs more than the rest of a pose draw."""
    cz, sz = math.cos(math.radians(rz_deg)), math.sin(math.radians(rz_deg))
    cy, sy = math.cos(math.radians(ry_deg)), math.sin(math.radians(ry_deg))
    cx, sx = math.cos(math.radians(rx_deg)), math.sin(math.radians(rx_deg))
    return np.array([
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ])


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])


def offset_pose(rng: np.random.Generator, T_world_des: np.ndarray, distance: float,
                translation: tuple[float, float], rotation_deg: tuple[float, float]) -> np.ndarray:
    """``T_world_cur`` = ``T_world_des`` moved by a random rigid offset in the desired camera's
    frame: a translation along a uniform direction of length log-uniform in ``translation``
    times ``distance`` (metres), and a rotation about a uniform axis by an angle log-uniform
    in ``rotation_deg``. Draw order: direction, length, axis, angle."""
    from ..geometry.se3 import rotation_from_rotvec

    t = _unit_vector(rng) * _log_uniform(rng, translation) * distance
    axis = _unit_vector(rng)
    angle = math.radians(_log_uniform(rng, rotation_deg))
    T_des_cur = np.eye(4)
    T_des_cur[:3, :3] = rotation_from_rotvec(axis * angle)
    T_des_cur[:3, 3] = t
    return T_world_des @ T_des_cur


def hemisphere_pose_pair(rng: np.random.Generator, cfg: PoseConfig, center, scene_scale: float = 1.0
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_des, T_world_cur): one desired and one current camera pose, drawn in that
    order from ``rng`` (see the module docstring)."""
    center = np.asarray(center, dtype=np.float64)
    T_des, r_des, el_des, az_des = _sample_spherical(rng, cfg.desired_radius, cfg.desired_elevation_deg,
                                                     cfg.desired_rz_deg, cfg.desired_ry_deg, cfg.desired_rx_deg,
                                                     center, scene_scale)
    if cfg.offset_translation is not None:
        return T_des, offset_pose(rng, T_des, r_des, cfg.offset_translation, cfg.offset_rotation_deg)
    if cfg.relative_radius is not None:
        r = r_des * _uniform(rng, cfg.relative_radius)
    else:
        r = _uniform(rng, cfg.current_radius) * scene_scale
    if cfg.relative_elevation_deg is not None:
        lo, hi = (math.radians(a) for a in cfg.current_elevation_deg)
        elevation = min(hi, max(lo, el_des + math.radians(_uniform(rng, cfg.relative_elevation_deg))))
    else:
        elevation = _sine_uniform_elevation(rng, cfg.current_elevation_deg)
    if cfg.relative_azimuth_deg is not None:
        azimuth = az_des + math.radians(_uniform(rng, cfg.relative_azimuth_deg))
    else:
        azimuth = float(rng.uniform(-math.pi, math.pi))
    T_cur = _perturbed_pose(rng, r, elevation, azimuth, center, cfg.current_rz_deg, cfg.current_ry_deg,
                            cfg.current_rx_deg)
    return T_des, T_cur


def center_in_view(T_world_cam: np.ndarray, K: Intrinsics, center) -> bool:
    """Whether ``center`` is in front of the camera and projects inside the image."""
    p = invert_pose(T_world_cam) @ np.append(np.asarray(center, dtype=np.float64), 1.0)
    if p[2] <= 0:
        return False
    u, v = K.project(p[None, :3])[0]
    return bool(0.0 <= u < K.width and 0.0 <= v < K.height)


def is_blank(rgb: np.ndarray, min_std: float = 2.0) -> bool:
    """An image with (nearly) no contrast: every channel's standard deviation below
    ``min_std`` grey levels (measured on every 4th row and column, for speed)."""
    import cv2

    _mean, std = cv2.meanStdDev(np.ascontiguousarray(np.asarray(rgb)[::4, ::4]))
    return bool(std.max() < min_std)


class VisibilityError(UserError):
    """No pose pair passed the visibility constraint within ``max_tries``; ``rejections``
    holds the counts by reason."""

    def __init__(self, message: str, rejections: dict):
        super().__init__(message)
        self.rejections = dict(rejections)


def sample_visible_pair(renderer, spec, rng: np.random.Generator, cfg: PoseConfig, K: Intrinsics,
                        depth: bool = False, segmentation: bool = False):
    """Draw pose pairs until one passes the visibility constraint, and render it.

    ``renderer`` must have ``spec`` loaded (``renderer.load_scene(spec)``); the desired image
    uses ``spec.light_for("desired")``, the current image ``spec.light_for("current")``.
    Returns ``(T_world_des, T_world_cur, (render_des, render_cur), rejections)``: the renders
    are :class:`~cnsdata.sim.render.RenderOutput` (depth / seg only as requested) and
    ``rejections`` counts the redraws by reason (``center_out_of_view``, ``few_object_pixels``,
    ``blank_image``) plus ``tries``. Raises :class:`VisibilityError` after ``cfg.max_tries``.
    """
    if renderer.spec is not spec and renderer.spec != spec:
        raise ValueError("the renderer holds another scene: call renderer.load_scene(spec) first")
    rejections = {"center_out_of_view": 0, "few_object_pixels": 0, "blank_image": 0, "tries": 0}
    for _ in range(cfg.max_tries):
        rejections["tries"] += 1
        T_des, T_cur = hemisphere_pose_pair(rng, cfg, spec.center, spec.scene_scale)
        if not (center_in_view(T_des, K, spec.center) and center_in_view(T_cur, K, spec.center)):
            rejections["center_out_of_view"] += 1
            continue
        renders, ok = [], True
        for T, which in ((T_des, "desired"), (T_cur, "current")):
            out = renderer.render(T, K, spec.light_for(which), depth=depth, segmentation=True)
            if is_blank(out.rgb) or not np.any(out.seg >= 0):
                rejections["blank_image"] += 1
                ok = False
                break
            fraction = np.count_nonzero(out.seg >= 1) / out.seg.size
            if fraction == 0.0 or fraction < cfg.min_object_fraction:  # all background counts too
                rejections["few_object_pixels"] += 1
                ok = False
                break
            if not segmentation:
                out.seg = None
            renders.append(out)
        if ok:
            return T_des, T_cur, (renders[0], renders[1]), rejections
    raise VisibilityError(f"scene {spec.scene_id}: no pose pair passed the visibility constraint in "
                          f"{cfg.max_tries} tries ({rejections})", rejections)
