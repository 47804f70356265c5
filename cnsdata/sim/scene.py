"""Scenes: a plain, serialisable spec of objects on a ground plane, and its random assembly.

A :class:`SceneSpec` holds everything needed to rebuild a scene exactly (the renderer, USD
export and evaluation all read it): the objects (catalog mesh, scale, settled pose,
material), the ground (texture, size), the light, an optional second light for the current
image (the paper's inconsistent illumination) and the scene scale d*.

Frames and units: the world has z up and the ground plane at z = 0; lengths are metres of
the scene *as rendered*, i.e. already multiplied by ``scene_scale``. An object's pose maps
scaled mesh-file coordinates to the world: ``p_world = R(orientation) @ (scale * p_file) +
position``, quaternions are (x, y, z, w).

:func:`assemble_scene` draws a scene from a generator: 1-6 objects from the catalog split of
the scene, sized to a bounding radius in metres, scattered within a radius of the centre with
a random yaw (optionally a full random orientation), dropped and settled with pybullet's
physics (small convex hulls), then materials, ground texture and lights. Settling runs in the
unit world (d* = 1) and the result is scaled by d*, so a scene at d* = 5 is the d* = 1 scene
magnified, exactly.

Split rule: a scene only uses meshes of its own split (``split`` argument), so val/test
scenes hold objects never seen in training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .catalog import SPLITS, Catalog, catalog_ref, hull_points, load_catalog
from .textures import TextureConfig, TextureSpec, sample_texture

SPEC_VERSION = 1


def _check_range(name: str, r, lo: float = -math.inf, hi: float = math.inf) -> None:
    if not (isinstance(r, tuple) and len(r) == 2):
        raise ValueError(f"{name} must be a (low, high) pair, got {r!r}")
    a, b = r
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
        raise ValueError(f"{name} must satisfy {lo} <= low <= high <= {hi}, got {r!r}")


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn (recipe section ``[scene]``; ``[textures]`` fills ``textures``).

    Lengths are metres in the unit world (d* = 1); the recipe's ``scene_scale`` multiplies
    them all."""

    catalog: str = "pybullet_data"
    """Catalog name or manifest path the objects come from."""
    min_objects: int = 1
    """Fewest objects in a scene."""
    max_objects: int = 6
    """Most objects in a scene (uniform count in [min_objects, max_objects])."""
    size_radius: tuple[float, float] = (0.05, 0.15)
    """Bounding radius of each object in metres, drawn uniformly."""
    placement_radius: float = 0.18
    """Objects are dropped at xy uniform in a disc of this radius (metres) around the centre."""
    full_orientation: bool = False
    """Drop objects in a uniformly random orientation instead of upright with a random yaw."""
    textureless: bool = False
    """Flat colours only: no texture on the ground or the objects (the hard cases)."""
    illumination_change: bool = False
    """Draw a second, independent light for the current image of each pair."""
    mesh_texture_probability: float = 0.5
    """Probability that a textured mesh keeps its own texture (tinted)."""
    object_texture_probability: float = 0.5
    """Otherwise, probability that an object gets a random texture instead of a flat colour
    (meshes without UV coordinates then show a flat colour from the texture)."""
    specular: tuple[float, float] = (0.0, 1.0)
    """Object specular colour coefficient range."""
    ground_size: float = 6.0
    """Side of the square ground plane in metres."""
    ground_tile: tuple[float, float] = (0.2, 1.0)
    """Side of one repeat of the ground texture in metres."""
    light_elevation_deg: tuple[float, float] = (25.0, 90.0)
    """Elevation of the light direction above the ground, degrees (azimuth is uniform)."""
    light_distance: tuple[float, float] = (1.0, 3.0)
    """Light distance in metres (the shadow map's placement)."""
    light_color_jitter: float = 0.25
    """Each light colour channel is uniform in [1 - jitter, 1]."""
    ambient: tuple[float, float] = (0.3, 0.8)
    """Ambient coefficient range."""
    diffuse: tuple[float, float] = (0.3, 0.9)
    """Diffuse coefficient range."""
    light_specular: tuple[float, float] = (0.0, 0.6)
    """Specular coefficient range of the light."""
    shadow_probability: float = 0.5
    """Probability that the light casts shadows."""
    settle_steps: int = 480
    """Most physics steps (1/240 s each) to settle; stops earlier once everything is at rest."""
    textures: TextureConfig = field(default_factory=TextureConfig)
    """Texture sources (recipe section ``[textures]``)."""

    def __post_init__(self):
        if not isinstance(self.catalog, str) or not self.catalog:
            raise ValueError("catalog must be a catalog name or manifest path")
        if not (1 <= self.min_objects <= self.max_objects <= 32):
            raise ValueError(f"min_objects/max_objects must satisfy 1 <= min <= max <= 32, "
                             f"got {self.min_objects}, {self.max_objects}")
        _check_range("size_radius", self.size_radius, 1e-4, 10.0)
        if not (0.0 <= self.placement_radius <= 10.0):
            raise ValueError(f"placement_radius must be in [0, 10] metres, got {self.placement_radius}")
        for name in ("full_orientation", "textureless", "illumination_change"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool")
        for name in ("mesh_texture_probability", "object_texture_probability", "shadow_probability",
                     "light_color_jitter"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        _check_range("specular", self.specular, 0.0, 10.0)
        if not (self.ground_size > 0):
            raise ValueError(f"ground_size must be positive, got {self.ground_size}")
        _check_range("ground_tile", self.ground_tile, 1e-3, 1e3)
        _check_range("light_elevation_deg", self.light_elevation_deg, 0.0, 90.0)
        _check_range("light_distance", self.light_distance, 1e-3, 1e3)
        for name in ("ambient", "diffuse", "light_specular"):
            _check_range(name, getattr(self, name), 0.0, 2.0)
        if not (10 <= self.settle_steps <= 10000):
            raise ValueError(f"settle_steps must be in [10, 10000], got {self.settle_steps}")
        if not isinstance(self.textures, TextureConfig):
            raise ValueError("textures must be a TextureConfig")


def _floats(x, n: int | None = None) -> list[float]:
    out = [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]
    if n is not None and len(out) != n:
        raise ValueError(f"expected {n} numbers, got {len(out)}")
    return out


def _tex_to(t: TextureSpec | None):
    return None if t is None else t.to_dict()


def _tex_from(d) -> TextureSpec | None:
    return None if d is None else TextureSpec.from_dict(d)


@dataclass(frozen=True)
class LightSpec:
    """A directional light as pybullet's renderers take it."""

    direction: tuple[float, float, float]
    """Unit vector from the scene towards the light (world frame)."""
    color: tuple[float, float, float]
    """RGB in 0..1."""
    distance: float
    """Metres (places the shadow map)."""
    ambient: float
    diffuse: float
    specular: float
    shadow: bool

    def to_dict(self) -> dict:
        return {"direction": _floats(self.direction, 3), "color": _floats(self.color, 3),
                "distance": float(self.distance), "ambient": float(self.ambient),
                "diffuse": float(self.diffuse), "specular": float(self.specular), "shadow": bool(self.shadow)}

    @classmethod
    def from_dict(cls, d: dict) -> "LightSpec":
        return cls(tuple(_floats(d["direction"], 3)), tuple(_floats(d["color"], 3)), float(d["distance"]),
                   float(d["ambient"]), float(d["diffuse"]), float(d["specular"]), bool(d["shadow"]))


@dataclass(frozen=True)
class ObjectSpec:
    """One object: a catalog mesh, its scale, settled pose and material."""

    catalog: str
    """Catalog name (or manifest path) the mesh belongs to."""
    mesh_id: str
    mesh_path: str
    """Mesh path relative to the catalog root (``Catalog.resolve`` finds the file)."""
    split: str
    """The mesh's catalog split (equals the scene's split)."""
    scale: float
    """Mesh-file units to metres (uniform), d* included."""
    position: tuple[float, float, float]
    """World position of the mesh file's origin, metres."""
    orientation: tuple[float, float, float, float]
    """World orientation of the mesh file's frame, quaternion (x, y, z, w)."""
    rgba: tuple[float, float, float, float]
    """Colour (multiplies the texture when there is one)."""
    specular: float
    """Specular colour coefficient (grey)."""
    texture: TextureSpec | None = None
    """A texture to apply, or None."""
    keep_mesh_texture: bool = False
    """Keep the mesh's own texture (from its MTL); ignored when ``texture`` is set."""

    def T_world_mesh(self) -> np.ndarray:
        """4 x 4 pose of the (unscaled) mesh frame: ``p_world = T[:3,:3] @ (scale p) + T[:3,3]``."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(self.orientation).as_matrix()
        T[:3, 3] = self.position
        return T

    def to_dict(self) -> dict:
        return {"catalog": self.catalog, "mesh_id": self.mesh_id, "mesh_path": self.mesh_path,
                "split": self.split, "scale": float(self.scale), "position": _floats(self.position, 3),
                "orientation": _floats(self.orientation, 4), "rgba": _floats(self.rgba, 4),
                "specular": float(self.specular), "texture": _tex_to(self.texture),
                "keep_mesh_texture": bool(self.keep_mesh_texture)}

    @classmethod
    def from_dict(cls, d: dict) -> "ObjectSpec":
        return cls(str(d["catalog"]), str(d["mesh_id"]), str(d["mesh_path"]), str(d["split"]),
                   float(d["scale"]), tuple(_floats(d["position"], 3)), tuple(_floats(d["orientation"], 4)),
                   tuple(_floats(d["rgba"], 4)), float(d["specular"]), _tex_from(d.get("texture")),
                   bool(d.get("keep_mesh_texture", False)))


@dataclass(frozen=True)
class GroundSpec:
    """The ground: a square at z = 0 centred on the world origin."""

    size: float
    """Side in metres (d* included)."""
    rgba: tuple[float, float, float, float]
    texture: TextureSpec | None = None
    texture_repeat: float = 1.0
    """How many times the texture repeats along each side."""

    def to_dict(self) -> dict:
        return {"size": float(self.size), "rgba": _floats(self.rgba, 4), "texture": _tex_to(self.texture),
                "texture_repeat": float(self.texture_repeat)}

    @classmethod
    def from_dict(cls, d: dict) -> "GroundSpec":
        return cls(float(d["size"]), tuple(_floats(d["rgba"], 4)), _tex_from(d.get("texture")),
                   float(d.get("texture_repeat", 1.0)))


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene; ``to_dict``/``from_dict`` round-trip through JSON exactly."""

    scene_id: str
    split: str
    """train / val / test: every object mesh is of this split."""
    scene_scale: float
    """d*: the scene is the unit-world scene magnified by this factor."""
    center: tuple[float, float, float]
    """World point the cameras look at (on the ground, among the objects), metres."""
    objects: tuple[ObjectSpec, ...]
    ground: GroundSpec
    light: LightSpec
    """Light of the desired image (and of the current image unless ``light_current``)."""
    light_current: LightSpec | None = None
    """Light of the current image when the illumination changes within a pair."""
    textureless: bool = False
    version: int = SPEC_VERSION

    def object_poses(self) -> dict[str, np.ndarray]:
        """``object_<k>`` -> 4 x 4 mesh-frame pose, as the shards' /tf messages name them."""
        return {f"object_{i}": o.T_world_mesh() for i, o in enumerate(self.objects)}

    def light_for(self, image: str) -> LightSpec:
        """The light of the ``"desired"`` or ``"current"`` image."""
        if image not in ("desired", "current"):
            raise ValueError(f"image must be 'desired' or 'current', got {image!r}")
        return self.light_current if (image == "current" and self.light_current is not None) else self.light

    def to_dict(self) -> dict:
        return {"version": self.version, "scene_id": self.scene_id, "split": self.split,
                "scene_scale": float(self.scene_scale), "center": _floats(self.center, 3),
                "objects": [o.to_dict() for o in self.objects], "ground": self.ground.to_dict(),
                "light": self.light.to_dict(),
                "light_current": None if self.light_current is None else self.light_current.to_dict(),
                "textureless": bool(self.textureless)}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        if int(d.get("version", SPEC_VERSION)) != SPEC_VERSION:
            raise ValueError(f"scene spec version {d.get('version')} is not {SPEC_VERSION}")
        lc = d.get("light_current")
        return cls(str(d["scene_id"]), str(d["split"]), float(d["scene_scale"]), tuple(_floats(d["center"], 3)),
                   tuple(ObjectSpec.from_dict(o) for o in d["objects"]), GroundSpec.from_dict(d["ground"]),
                   LightSpec.from_dict(d["light"]), None if lc is None else LightSpec.from_dict(lc),
                   bool(d.get("textureless", False)))


# --- physics -------------------------------------------------------------------------------


class _Physics:
    """One pybullet DIRECT client per process for settling, reset before every scene (a
    forked worker makes its own instead of sharing its parent's)."""

    client: int | None = None
    pid: int | None = None

    @classmethod
    def get(cls) -> int:
        import os

        from ._pybullet import import_pybullet

        p = import_pybullet()

        if cls.client is None or cls.pid != os.getpid() or not p.isConnected(cls.client):
            from ._pybullet import connect_direct

            cls.client, cls.pid = connect_direct(), os.getpid()
        return cls.client


GRAVITY = 9.81
TIMESTEP = 1.0 / 240.0
ROLLING_FRICTION = 0.03
ANGULAR_DAMPING = 0.4


def settle(hulls: list[np.ndarray], positions: np.ndarray, quats: np.ndarray, max_steps: int
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop convex bodies on the plane z = 0 and let them come to rest.

    ``hulls[i]`` are the hull points [N_i, 3] of body i in its own frame (metres, unit
    world); ``positions`` [n, 3] and ``quats`` [n, 4] (xyzw) its start pose. Returns the final
    positions, quaternions and the number of steps taken. Deterministic: the client is reset,
    and bodies are created in order.
    """
    from ._pybullet import import_pybullet

    p = import_pybullet()

    c = _Physics.get()
    p.resetSimulation(physicsClientId=c)
    p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
    p.setPhysicsEngineParameter(fixedTimeStep=TIMESTEP, numSolverIterations=20, deterministicOverlappingPairs=1,
                                physicsClientId=c)
    plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c), physicsClientId=c)
    p.changeDynamics(plane, -1, lateralFriction=0.9, physicsClientId=c)
    bodies = []
    for pts, pos, q in zip(hulls, positions, quats):
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(pts).tolist(), physicsClientId=c)
        b = p.createMultiBody(0.2, shape, -1, list(map(float, pos)), list(map(float, q)), physicsClientId=c)
        p.changeDynamics(b, -1, lateralFriction=0.9, rollingFriction=ROLLING_FRICTION,
                         spinningFriction=ROLLING_FRICTION, linearDamping=0.2, angularDamping=ANGULAR_DAMPING,
                         physicsClientId=c)
        bodies.append(b)
    steps, calm = 0, 0
    while steps < max_steps:
        for _ in range(20):
            p.stepSimulation(physicsClientId=c)
        steps += 20
        # At rest when every body is slow at two checks in a row (one check can catch a
        # wobbling body at its turning point).
        slow = all(np.linalg.norm(v) < 0.005 and np.linalg.norm(w) < 0.05
                   for v, w in (p.getBaseVelocity(b, physicsClientId=c) for b in bodies))
        calm = calm + 1 if slow else 0
        if steps >= 60 and calm >= 2:
            break
    out_pos, out_q = [], []
    for b in bodies:
        pos, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
        out_pos.append(pos)
        out_q.append(q)
    return np.array(out_pos, dtype=np.float64), np.array(out_q, dtype=np.float64), steps


# --- assembly ------------------------------------------------------------------------------


def _random_color(rng: np.random.Generator) -> np.ndarray:
    import colorsys

    h, s, v = rng.random(), rng.uniform(0.15, 1.0), rng.uniform(0.3, 1.0)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def sample_light(rng: np.random.Generator, cfg: SceneConfig, scene_scale: float) -> LightSpec:
    """A random directional light (distances times d*)."""
    el = math.radians(_uniform(rng, cfg.light_elevation_deg))
    az = rng.uniform(-math.pi, math.pi)
    direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    color = tuple(float(c) for c in rng.uniform(1.0 - cfg.light_color_jitter, 1.0, 3))
    return LightSpec(direction, color, _uniform(rng, cfg.light_distance) * scene_scale,
                     _uniform(rng, cfg.ambient), _uniform(rng, cfg.diffuse), _uniform(rng, cfg.light_specular),
                     bool(rng.random() < cfg.shadow_probability))


def _place(rng: np.random.Generator, radii: np.ndarray, placement_radius: float) -> np.ndarray:
    """Drop positions [n, 3]: xy uniform in the disc, trying to keep bounding circles apart;
    bodies whose spheres would still overlap are lifted above the earlier ones."""
    placed = []
    for r in radii:
        for _ in range(20):
            rho, phi = placement_radius * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
            xy = np.array([rho * math.cos(phi), rho * math.sin(phi)])
            if all(np.linalg.norm(xy - q[:2]) > r + rq for q, rq in placed):
                break
        z = r + 0.002
        for q, rq in placed:  # lift until the bounding spheres are apart
            dxy = np.linalg.norm(xy - q[:2])
            if dxy < r + rq:
                z = max(z, q[2] + math.sqrt((r + rq + 0.002) ** 2 - dxy**2))
        placed.append((np.array([xy[0], xy[1], z]), r))
    return np.array([q for q, _ in placed])


def assemble_scene(rng: np.random.Generator, catalog: Catalog | str, cfg: SceneConfig, scene_scale: float,
                   split: str, scene_id: str, timings: dict | None = None) -> SceneSpec:
    """Draw and settle one scene (see the module docstring); deterministic in ``rng``'s state.

    ``catalog`` is a :class:`~cnsdata.sim.catalog.Catalog` or a name/path for
    :func:`~cnsdata.sim.catalog.load_catalog`; only its meshes of ``split`` are used. When
    ``timings`` is a dict, the seconds spent on collision hulls and on settling are added to
    its ``"hulls"`` and ``"settle"`` keys (for the benchmark).
    """
    import time
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not (scene_scale > 0 and math.isfinite(scene_scale)):
        raise ValueError(f"scene_scale must be positive, got {scene_scale}")
    cat = load_catalog(catalog)
    pool = cat.by_split(split)
    if not pool:
        raise ValueError(f"catalog {cat.name!r} has no mesh in split {split!r}")
    cat_name = catalog_ref(catalog, cat)

    # 1. Objects, sizes and drop poses (unit world).
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    entries = [pool[int(i)] for i in rng.integers(0, len(pool), n)]
    radii = np.array([_uniform(rng, cfg.size_radius) for _ in range(n)])
    if cfg.full_orientation:
        rots = Rotation.random(n, random_state=rng)
    else:
        rots = Rotation.from_euler("z", rng.uniform(-math.pi, math.pi, (n, 1)))
    start = _place(rng, radii, cfg.placement_radius)

    # 2. Settle convex hulls centred on each mesh's bounds centre.
    t0 = time.perf_counter()
    scales = radii / np.array([e.radius for e in entries])
    hulls = []
    for e, s in zip(entries, scales):
        pts = hull_points(cat.render_path(e))
        hulls.append((pts - np.asarray(e.center)) * s)
    t1 = time.perf_counter()
    pos, quats, _ = settle(hulls, start, rots.as_quat(), cfg.settle_steps)
    if timings is not None:
        timings["hulls"] = timings.get("hulls", 0.0) + t1 - t0
        timings["settle"] = timings.get("settle", 0.0) + time.perf_counter() - t1

    # 3. Materials.
    objects = []
    for e, s, p_body, q in zip(entries, scales, pos, quats):
        R = Rotation.from_quat(q).as_matrix()
        p_mesh = p_body - R @ (np.asarray(e.center) * s)  # body frame sits at the bounds centre
        texture, keep = None, False
        if cfg.textureless:
            rgb = _random_color(rng)
        elif e.textured and rng.random() < cfg.mesh_texture_probability:
            keep, rgb = True, rng.uniform(0.75, 1.0, 3)
        elif rng.random() < cfg.object_texture_probability:
            texture, rgb = sample_texture(rng, cfg.textures), rng.uniform(0.8, 1.0, 3)
        else:
            rgb = _random_color(rng)
        objects.append(ObjectSpec(
            catalog=cat_name, mesh_id=e.id, mesh_path=e.path, split=e.split, scale=float(s * scene_scale),
            position=tuple(float(v) for v in p_mesh * scene_scale), orientation=tuple(float(v) for v in q),
            rgba=(float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0), specular=_uniform(rng, cfg.specular),
            texture=texture, keep_mesh_texture=keep))

    # 4. Ground and lights.
    if cfg.textureless:
        ground = GroundSpec(cfg.ground_size * scene_scale, (*map(float, _random_color(rng)), 1.0))
    else:
        tile = _uniform(rng, cfg.ground_tile)
        tint = rng.uniform(0.8, 1.0, 3)
        ground = GroundSpec(cfg.ground_size * scene_scale, (*map(float, tint), 1.0),
                            sample_texture(rng, cfg.textures), cfg.ground_size / tile)
    light = sample_light(rng, cfg, scene_scale)
    light_current = sample_light(rng, cfg, scene_scale) if cfg.illumination_change else None
    center = (float(pos[:, 0].mean() * scene_scale), float(pos[:, 1].mean() * scene_scale), 0.0)
    return SceneSpec(scene_id, split, float(scene_scale), center, tuple(objects), ground, light, light_current,
                     cfg.textureless)
