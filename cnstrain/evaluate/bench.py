"""Benchmark episode sets: bench recipes (TOML) and the versioned manifests built from them.

A bench recipe (``recipes/bench/*.toml``) fixes everything about a set of closed-loop
episodes: the seed, the number of episodes, the camera, the scene randomisation (a
:class:`~cnsdata.sim.scene.SceneConfig`), the pose protocol (a :class:`~cnsdata.sim.sampling.PoseConfig`),
the scene scale and the loop (dt, gain, step limit, stop rule, success thresholds).

Building a manifest from a recipe is deterministic: episode i draws its scene and a pose pair
both views see with :mod:`cnsdata.sim.draw` (as the datasets do), from the generators of the
purposes ``bench-scene`` and ``bench-poses`` at (seed, i) in that module's seed scheme. Scenes use meshes of the catalog's **test** split only, so no trained object appears.
The manifest (``manifests/benchmarks/NAME.json``) stores each episode's scene spec, desired and
initial camera poses, K and d*, so an episode is rebuilt exactly without drawing anything, plus
the recipe, its hash and a format version.

Two knobs reproduce the paper's environment rows (Table I, rows 3-6):

- ``camera.focal_scale``: f as a multiple of the same-field-of-view canonical camera's (f =
  width). At 512 px, 0.5 and 1.5 are the paper's f = 256 and 768.
- ``camera_distance_scale``: multiplies the camera radii only (objects keep their size), so
  with ``focal_scale = camera_distance_scale = s`` the images look alike while the depth of the
  scene, d*, is s times the default ("we also zoom the scene by the same scale").

``scene_scale`` instead magnifies everything (objects and camera radii): the images are those
of the unit world and only d* changes (the scale variants 0.2 / 1 / 5).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from cnsdata.config import ConfigError, apply_overrides, from_dict, read_toml, recipe_hash, to_dict
from cnsdata.control.servo import DT, GAIN
from cnsdata.errors import UserError
from cnsdata.geometry import Intrinsics, pose_errors
from cnsdata.sim.camera import BenchCamera
from cnsdata.sim.draw import draw_pair, draw_scene, rng_for
from cnsdata.sim.sampling import PoseConfig
from cnsdata.sim.scene import SceneConfig, SceneSpec

MANIFEST_VERSION = 1
"""Format version of benchmark manifests; bumped whenever an episode's meaning changes."""
MANIFEST_KIND = "cns-benchmark"
@dataclass(frozen=True)
class LoopConfig:
    """The closed loop and what counts as success (the predecessor's protocol by default)."""

    dt: float = DT
    """Integration step in seconds (:data:`cnsdata.control.servo.DT`)."""
    gain: float = GAIN
    """lambda: the loop commands gain * policy velocity (:data:`cnsdata.control.servo.GAIN`)."""
    max_steps: int = 600
    """Policy calls before the episode is stopped."""
    stop_velocity: float = 1e-3
    """Converged when the policy's unit-world speed sqrt(|nu / d*|^2 + |omega|^2) (1/s, gain 1)
    stays below this for ``stop_patience`` consecutive steps."""
    stop_patience: int = 3
    """Consecutive calm steps that stop the episode."""
    lost_patience: int = 10
    """Consecutive steps without an estimate (the policy returned zero, e.g. too few matches)
    that stop the episode: the camera no longer moves, so nothing would change."""
    diverge_ratio: float = 10.0
    """Stop (a failure) when the translation error exceeds this many times d*."""
    success_translation: float = 0.1
    """Success: final translation error below this fraction of the target distance d*."""
    success_rotation_deg: float = 10.0
    """Success: final rotation error below this many degrees."""

    def __post_init__(self):
        if not (0 < self.dt <= 1.0):
            raise ValueError(f"dt must be in (0, 1] seconds, got {self.dt}")
        if not (0 < self.gain <= 100):
            raise ValueError(f"gain must be in (0, 100], got {self.gain}")
        if not (1 <= self.max_steps <= 100000):
            raise ValueError(f"max_steps must be in [1, 100000], got {self.max_steps}")
        if not (self.stop_velocity >= 0):
            raise ValueError(f"stop_velocity must be non-negative, got {self.stop_velocity}")
        if not (self.stop_patience >= 1 and self.lost_patience >= 1):
            raise ValueError(f"stop_patience and lost_patience must be at least 1, got {self.stop_patience}, "
                             f"{self.lost_patience}")
        if not (self.diverge_ratio > 0):
            raise ValueError(f"diverge_ratio must be positive, got {self.diverge_ratio}")
        if not (0 < self.success_translation <= 10):
            raise ValueError(f"success_translation must be in (0, 10], got {self.success_translation}")
        if not (0 < self.success_rotation_deg <= 180):
            raise ValueError(f"success_rotation_deg must be in (0, 180], got {self.success_rotation_deg}")


@dataclass(frozen=True)
class BenchRecipe:
    """One benchmark episode set (see the module docstring)."""

    name: str = "bench"
    """Names the set; the manifest is manifests/benchmarks/NAME.json."""
    description: str = ""
    """One line for tables and docs."""
    seed: int = 0
    """Root seed of every draw."""
    episodes: int = 20
    """Episodes in the set (the paper uses 20 per configuration)."""
    split: Literal["train", "val", "test"] = "test"
    """Catalog split of the meshes (test: objects never trained on)."""
    renderer: Literal["tiny", "egl"] = "tiny"
    """pybullet's CPU TinyRenderer or the EGL plugin."""
    scene_scale: float = 1.0
    """Magnifies the whole scene (objects and camera radii)."""
    camera_distance_scale: float = 1.0
    """Multiplies the camera radii only (with focal_scale: the paper's zoomed environments)."""
    camera: BenchCamera = field(default_factory=BenchCamera)
    loop: LoopConfig = field(default_factory=LoopConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)

    def __post_init__(self):
        if not self.name or any(c in self.name for c in "/\\ "):
            raise ValueError(f"name must be a non-empty word without slashes or spaces, got {self.name!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        if not (1 <= self.episodes <= 100000):
            raise ValueError(f"episodes must be in [1, 100000], got {self.episodes}")
        for key in ("scene_scale", "camera_distance_scale"):
            v = getattr(self, key)
            if not (math.isfinite(v) and 1e-3 <= v <= 1e3):
                raise ValueError(f"{key} must be in [0.001, 1000], got {v}")

    @property
    def hash(self) -> str:
        return recipe_hash(self)

    def pose_config(self) -> PoseConfig:
        """The pose protocol with the camera radii times ``camera_distance_scale``."""
        s = self.camera_distance_scale
        p = self.poses
        return dataclasses.replace(
            p,
            desired_radius=(p.desired_radius[0] * s, p.desired_radius[1] * s),
            current_radius=(p.current_radius[0] * s, p.current_radius[1] * s),
        )


def load_bench_recipe(path: str | Path, sets: Sequence[str] = ()) -> BenchRecipe:
    """Read a bench recipe; ``sets``: ``key.path=value`` overrides, as ``--set`` gives them."""
    return from_dict(BenchRecipe, apply_overrides(read_toml(path), sets), path)


# ------------------------------------------------------------------------------ episodes


@dataclass
class Episode:
    """One closed-loop episode, exactly as the manifest stores it."""

    index: int
    spec: SceneSpec
    T_world_des: np.ndarray
    T_world_cur: np.ndarray
    """Initial current camera pose."""
    K: Intrinsics
    d_star: float
    """Depth (metres) of the scene centre in the desired camera: the scene scale the policy is
    given and the target distance of the success rule."""

    def to_dict(self) -> dict:
        # the initial errors of the poses as the manifest stores them (rounded), so a manifest
        # read back and written again is the same text
        te, re = pose_errors(np.array(_rounded(self.T_world_des.tolist())), np.array(_rounded(self.T_world_cur.tolist())))
        return {"index": self.index, "scene": self.spec.to_dict(),
                "T_world_des": self.T_world_des.tolist(), "T_world_cur": self.T_world_cur.tolist(),
                "K": self.K.to_dict(), "d_star": self.d_star,
                "initial_te_m": te, "initial_re_deg": re}

    @classmethod
    def from_dict(cls, d: dict) -> "Episode":
        return cls(int(d["index"]), SceneSpec.from_dict(d["scene"]), np.array(d["T_world_des"], dtype=np.float64),
                   np.array(d["T_world_cur"], dtype=np.float64), Intrinsics.from_dict(d["K"]), float(d["d_star"]))


@dataclass
class Benchmark:
    """A loaded manifest: the recipe it came from and its episodes."""

    recipe: BenchRecipe
    episodes: list[Episode]
    source: str = ""
    """Where it was read from: a manifest's path, or a bench recipe's (then ``sets``)."""
    sets: tuple[str, ...] = ()
    """The ``--set`` overrides of the recipe it was built from (with ``source``, enough to build
    the same episodes again: their recipe hash says so)."""

    @property
    def name(self) -> str:
        return self.recipe.name

    def to_dict(self) -> dict:
        return {"kind": MANIFEST_KIND, "version": MANIFEST_VERSION, "name": self.recipe.name,
                "description": self.recipe.description, "recipe_hash": self.recipe.hash,
                "recipe": to_dict(self.recipe), "episodes": [e.to_dict() for e in self.episodes]}


def build_episode(recipe: BenchRecipe, index: int, renderer, catalog) -> Episode:
    """Draw episode ``index`` of ``recipe`` (a pure function of the recipe and the index)."""
    spec = draw_scene(rng_for(recipe.seed, "bench-scene", index), catalog, recipe.scene, recipe.scene_scale,
                      recipe.split, f"{recipe.name}-{index:04d}", renderer, {catalog.name: catalog})
    K = recipe.camera.intrinsics()
    pair = draw_pair(renderer, spec, rng_for(recipe.seed, "bench-poses", index), recipe.pose_config(), K)
    return Episode(index, spec, pair.T_world_des, pair.T_world_cur, K, pair.d_star)


def build_benchmark(recipe: BenchRecipe, progress: bool = False) -> Benchmark:
    """All episodes of ``recipe`` (deterministic; about 0.2 s per episode)."""
    from tqdm import tqdm

    from cnsdata.sim.catalog import load_catalog
    from cnsdata.sim.render import Renderer

    catalog = load_catalog(recipe.scene.catalog)
    if not catalog.by_split(recipe.split):
        raise UserError(f"catalog {catalog.name!r} has no mesh in split {recipe.split!r}")
    with Renderer(recipe.camera.width, recipe.camera.height, engine=recipe.renderer) as r:
        eps = [build_episode(recipe, i, r, catalog)
               for i in tqdm(range(recipe.episodes), desc=f"build {recipe.name}", disable=not progress)]
    return Benchmark(recipe, eps, source="<built>")


MANIFEST_DIGITS = 10
"""Significant digits of every float a manifest stores. The poses are drawn with numpy's
transcendental functions, whose last bit differs between CPUs (vectorised paths), and the
derived figures (d*, initial errors) with it: rounded, a set rebuilds byte for byte on any
machine (a value rounds differently only when its last bit sits at a rounding boundary,
about one chance in 10^6 per value), and 10 digits are far below anything the loop resolves
(sub-nanometre)."""


def _rounded(value):
    if isinstance(value, float):
        return float(f"{value:.{MANIFEST_DIGITS}g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value


def manifest_text(bench: Benchmark) -> str:
    """The manifest's JSON text: sorted keys, floats to MANIFEST_DIGITS significant digits."""
    return json.dumps(_rounded(bench.to_dict()), indent=1, sort_keys=True) + "\n"


def write_manifest(bench: Benchmark, path: str | Path) -> Path:
    from cnsdata.fileio import atomic_write_text

    return atomic_write_text(path, manifest_text(bench))


def read_manifest(path: str | Path) -> Benchmark:
    path = Path(path)
    if not path.is_file():
        raise UserError("no such benchmark manifest", path)
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"not a JSON benchmark manifest ({exc})", path) from None
    if not isinstance(d, dict) or d.get("kind") != MANIFEST_KIND:
        raise UserError(f"not a benchmark manifest (kind is not {MANIFEST_KIND!r})", path)
    if d.get("version") != MANIFEST_VERSION:
        raise UserError(f"benchmark manifest version {d.get('version')!r}, this code reads {MANIFEST_VERSION}", path)
    recipe = from_dict(BenchRecipe, d.get("recipe", {}), path, prefix="recipe.")
    if d.get("recipe_hash") != recipe.hash:
        raise UserError("recipe_hash does not match the recipe stored in the manifest (edited by hand?)", path)
    try:
        eps = [Episode.from_dict(e) for e in d["episodes"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"malformed episode ({type(exc).__name__}: {exc})", path) from None
    if len(eps) != recipe.episodes:
        raise UserError(f"holds {len(eps)} episodes, its recipe says {recipe.episodes}", path)
    return Benchmark(recipe, eps, source=str(path))


DEFAULT_MANIFEST_DIR = Path(__file__).resolve().parents[2] / "manifests" / "benchmarks"


def load_benchmark(path: str | Path, manifest_dir: str | Path | None = DEFAULT_MANIFEST_DIR,
                   progress: bool = False, sets: Sequence[str] = ()) -> Benchmark:
    """A benchmark from a manifest (.json) or a bench recipe (.toml), with ``sets`` (the
    ``key.path=value`` overrides of ``--set``, recipes only) applied.

    For a recipe, the committed manifest ``manifest_dir/NAME.json`` is used when its recipe
    hash matches (it is what building would give); otherwise the episodes are built.
    """
    path = Path(path)
    if path.suffix == ".json" and sets:
        raise UserError("--set overrides a bench recipe's values, not a manifest's: give the recipe (.toml)", path)
    if path.suffix == ".json":
        return read_manifest(path)
    if path.suffix != ".toml":
        raise UserError("--bench must be a bench recipe (.toml) or a benchmark manifest (.json)", path)
    recipe = load_bench_recipe(path, sets)
    if manifest_dir is not None:
        cand = Path(manifest_dir) / f"{recipe.name}.json"
        if cand.is_file():
            try:
                bench = read_manifest(cand)
            except (UserError, ConfigError):
                bench = None
            if bench is not None and bench.recipe.hash == recipe.hash:
                return bench
    return dataclasses.replace(build_benchmark(recipe, progress=progress), source=str(path), sets=tuple(sets))
