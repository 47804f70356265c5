"""DAgger shards, the torch-free half: settings, episode starts, expert labels, shards, manifest.

The paper trains with two sampling processes: the offline one (``cnsdata generate``) and
DAgger, which rolls out the policy being trained so the data covers the states it actually
visits, each relabelled by the expert (PBVS on the true pose). Rolling out needs the policy,
hence torch: that half is :mod:`cnstrain.dagger` (``cnstrain dagger``). This module holds
everything else, and imports no torch and no cnstrain:

- :class:`DaggerSettings`, the ``[dagger]`` table of a data recipe (:func:`load_dagger_recipe`);
- :class:`DaggerWorld`, one worker's renderer and catalog: :meth:`DaggerWorld.start` draws
  episode (w, n)'s scene and desired/initial pose pair like the offline data (the ``dagger``
  purpose of :mod:`cnsdata.sim.draw`), :meth:`DaggerWorld.relabel` gives the expert's label and
  velocity at a state and whether the state is abnormal (camera below the ground, scene centre
  out of view, too far), :meth:`DaggerWorld.sample` the stored sample of a state;
- :func:`collect_shards`, a worker's shard loop: shards of whole episodes, written
  atomically like offline shards and added to the DAgger dataset's manifest under its lock
  (:func:`ensure_manifest` creates it), so a trainer reading it never sees an unfinished
  shard and killing a collector loses at most the shard it was writing. It asks a
  :class:`Rollouts` (the policy half) to refresh its policy before each shard and to run
  each episode.

Given the checkpoint and the seed, a shard's content is deterministic.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np

from ..config import add_set_argument, apply_overrides, from_dict, read_toml, recipe_hash
from ..control.servo import DT, GAIN
from ..errors import UserError
from ..geometry import Intrinsics, pose_errors
from ..storage import add_storage_argument, open_root
from .manifest import SHARD_DIR, Manifest, ShardEntry, add_shard, create_manifest, shard_rel
from .recipe import DataRecipe

INDEX_STRIDE = 10**9
"""Sample indices of worker w start at w * INDEX_STRIDE (unique across workers)."""


@dataclass(frozen=True)
class DaggerSettings:
    """The ``[dagger]`` table of a data recipe (the rest of the recipe draws the episodes)."""

    beta_start: float = 1.0
    """Share of the expert in the commanded velocity at training step 0."""
    beta_end: float = 0.0
    """Share of the expert once the checkpoint's step reaches ``beta_steps``."""
    beta_steps: int = 1000
    """Training steps over which beta goes linearly from beta_start to beta_end."""
    max_steps: int = 200
    """Steps per episode at most."""
    episodes_per_shard: int = 4
    gain: float = GAIN
    """Closed-loop gain (by default the benchmark's, :data:`cnsdata.control.servo.GAIN`)."""
    dt: float = DT
    """Integration step in seconds (by default the benchmark's, :data:`cnsdata.control.servo.DT`)."""
    converged_translation: float = 0.005
    """Convergence: translation error below this fraction of d* ..."""
    converged_rotation_deg: float = 0.5
    """... and rotation error below this many degrees."""
    too_far: float = 2.5
    """Abnormal when the camera is farther than this many d* from the scene centre."""
    seed: int = 0

    def __post_init__(self):
        for name in ("beta_start", "beta_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"dagger.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.beta_steps < 1 or self.max_steps < 1 or self.episodes_per_shard < 1:
            raise ValueError("dagger.beta_steps, max_steps and episodes_per_shard must be at least 1")
        if not (self.gain > 0 and self.dt > 0 and self.too_far > 1):
            raise ValueError("dagger.gain and dagger.dt must be positive and dagger.too_far > 1")

    def beta(self, checkpoint_step: int) -> float:
        f = min(1.0, max(0, checkpoint_step) / self.beta_steps)
        return float(self.beta_start + (self.beta_end - self.beta_start) * f)


def load_dagger_recipe(path: str | Path, sets: Sequence[str] = ()) -> tuple[DataRecipe, DaggerSettings]:
    """A data recipe with an optional ``[dagger]`` table; ``sets``: ``key.path=value``
    overrides (``dagger.gain=2`` among them), as ``--set`` gives them."""
    data = apply_overrides(read_toml(path), sets)
    dagger = data.pop("dagger", {})
    if not isinstance(dagger, dict):
        from ..errors import ConfigError

        raise ConfigError("key 'dagger': expected a table", path)
    return from_dict(DataRecipe, data, path), from_dict(DaggerSettings, dagger, path, prefix="dagger.")


@dataclass
class EpisodeStart:
    """Episode (w, n) as drawn: its scene (loaded in the renderer), camera and pose pair."""

    eid: str
    """``wWW-eNNNNNNN``."""
    split: str
    spec: object
    """The SceneSpec."""
    K: Intrinsics
    T_world_des: np.ndarray
    T_world_cur: np.ndarray
    """The initial current pose."""
    d_star: float
    desired: object
    """The desired view's RenderOutput."""
    desired_image: bytes
    """The desired image, encoded once for all the episode's samples."""
    objects: dict
    """Object poses, shared by the episode's samples."""


@dataclass
class Relabel:
    """The expert at one state of an episode."""

    label: np.ndarray
    """The stored label (normalised PBVS of the pair)."""
    observation: object
    """The :class:`~cnsdata.control.policy.Observation` of the state (what the policy acts on too)."""
    v_expert: np.ndarray
    """PBVS on the true pose (gain 1)."""
    abnormal: bool
    """Camera below the ground, scene centre out of view, or farther than ``too_far`` d*:
    the expert takes over."""


class DaggerWorld:
    """One collector worker's torch-free side: a renderer and the catalog of a recipe."""

    def __init__(self, recipe: DataRecipe, settings: DaggerSettings, worker: int):
        from ..sim.catalog import load_catalog
        from ..control.policy import PBVSOracle
        from ..sim.render import Renderer

        self.recipe, self.settings, self.worker = recipe, settings, worker
        self.catalog = load_catalog(recipe.scene.catalog)
        self.renderer = Renderer(recipe.camera.width, recipe.camera.height, engine=recipe.renderer)
        self.expert = PBVSOracle()

    def close(self):
        self.renderer.close()

    def start(self, n: int) -> EpisodeStart | None:
        """Draw episode n of this worker: focal scale, then scene and pose pair from the one
        generator of the ``dagger`` purpose at (w, n), the scene redrawn while its pair finds
        no view; None when no draw does."""
        from ..sim.draw import NoVisibleScene, draw_pair, draw_scene, redraw_scenes, rng_for, scene_split
        from .shards import encode_image

        r, st = self.recipe, self.settings
        rng = rng_for(st.seed, "dagger", self.worker, n)
        eid = f"w{self.worker:02d}-e{n:07d}"
        split = scene_split(r.seed, r.split_weights, self.worker * INDEX_STRIDE + n)
        K = r.camera.intrinsics(float(rng.uniform(*r.camera.focal_scale)) if not r.camera.canonical else 1.0)

        def attempt(_a: int):
            spec = draw_scene(rng, self.catalog, r.scene, r.scene_scale, split, f"dagger-{eid}", self.renderer,
                              {self.catalog.name: self.catalog})
            return spec, draw_pair(self.renderer, spec, rng, r.poses, K, depth=r.output.store_depth)

        try:
            spec, pair = redraw_scenes(attempt)
        except NoVisibleScene:
            return None
        return EpisodeStart(eid, split, spec, K, pair.T_world_des, pair.T_world_cur, pair.d_star, pair.desired,
                            encode_image(pair.desired.rgb, r.output.codec, r.output.jpeg_quality), spec.object_poses())

    def relabel(self, start: EpisodeStart, T_cur: np.ndarray, current_rgb: np.ndarray) -> Relabel:
        """The expert's label and velocity at the state (T_cur, its image)."""
        from .generate import pair_label
        from ..control.policy import Observation
        from ..sim.sampling import center_in_view

        d_star, center = start.d_star, np.asarray(start.spec.center, dtype=np.float64)
        obs = Observation(current_rgb, start.desired.rgb, start.K, d_star, T_cur, start.T_world_des)
        abnormal = (
            T_cur[2, 3] <= 0.01 * d_star
            or not center_in_view(T_cur, start.K, center)
            or np.linalg.norm(T_cur[:3, 3] - center) > self.settings.too_far * d_star
        )
        return Relabel(pair_label(self.recipe, start.T_world_des, T_cur, d_star, start.K), obs,
                       self.expert.act(obs), bool(abnormal))

    def converged(self, start: EpisodeStart, T_cur: np.ndarray) -> bool:
        """Translation error below ``converged_translation`` d* and rotation error below
        ``converged_rotation_deg``."""
        te, re = pose_errors(start.T_world_des, T_cur)
        return bool(te < self.settings.converged_translation * start.d_star and re < self.settings.converged_rotation_deg)

    def sample(self, start: EpisodeStart, index: int, T_cur: np.ndarray, current, label: np.ndarray, episode: dict):
        """The stored :class:`~cnsdata.dataset.shards.Sample` of a state (``current``: its RenderOutput)."""
        from .shards import Sample, depth_stride_view, encode_image

        o = self.recipe.output
        des = start.desired
        return Sample(
            index=index,
            sample_id=f"d{index:012d}",
            scene_id=start.spec.scene_id,
            split=start.split,
            d_star=start.d_star,
            label=label,
            T_world_des=start.T_world_des,
            T_world_cur=T_cur,
            K=start.K,
            codec=o.codec,
            desired_image=start.desired_image,
            current_image=encode_image(current.rgb, o.codec, o.jpeg_quality),
            desired_depth=None if des.depth is None else depth_stride_view(des.depth, o.depth_stride),
            current_depth=None if current.depth is None else depth_stride_view(current.depth, o.depth_stride),
            depth_encoding=o.depth_encoding,
            objects=start.objects,
            episode=episode,
        )


class Rollouts(Protocol):
    """What :func:`collect_shards` needs of the policy half (``cnstrain.dagger``)."""

    checkpoint_step: int
    """Training step of the checkpoint in use (recorded per shard and sample)."""
    renderer_name: str

    def refresh_policy(self) -> None:
        """Use the run's latest complete checkpoint if it is newer (wait for the first)."""

    def episode(self, n: int, first_index: int, writer) -> int:
        """Run episode n, add its samples (indices from ``first_index``) to ``writer``;
        returns how many."""


def shard_name(worker: int, k: int) -> str:
    """Worker ``worker``'s k-th shard."""
    return f"dagger-w{worker:02d}-{k:06d}.mcap"


def dagger_manifest_recipe(recipe: DataRecipe, settings: DaggerSettings) -> dict:
    """The recipe a DAgger dataset's manifest holds (and hashes): the data recipe with its
    ``dagger`` table."""
    d = recipe.to_dict()
    d["dagger"] = dataclasses.asdict(settings)
    return d


def ensure_manifest(out_dir, recipe: DataRecipe, settings: DaggerSettings) -> None:
    """Create the DAgger dataset's (empty) manifest unless it exists: the recipe with its
    ``dagger`` table, library versions, git revision and renderer (under the dataset's lock,
    or by a conditional create in a store). ``out_dir``: a folder, a URL or a root."""
    from .generate import RENDERER_NAMES, git_revision, library_versions

    d = dagger_manifest_recipe(recipe, settings)
    create_manifest(
        out_dir,
        Manifest(kind="dagger", recipe=d, recipe_hash=recipe_hash(d), versions=library_versions(),
                 git_revision=git_revision(), renderer=RENDERER_NAMES[recipe.renderer], planned_shards=None),
    )


def collect_shards(out_dir, recipe: DataRecipe, settings: DaggerSettings, worker: int, rollouts: Rollouts,
                   episodes: int = 0, stop_after_s: float = 0.0, log: Callable[[str], None] | None = None) -> int:
    """Worker ``worker``'s shard loop: episodes of ``rollouts`` until ``episodes`` (0: no limit)
    or ``stop_after_s``, ``episodes_per_shard`` to a shard. Resumes after the shards the worker
    already wrote; ``log`` is told of each shard written. Returns the samples written.
    ``out_dir``: a folder, an object-store URL or a root (:func:`cnsdata.storage.open_root`);
    in a store each shard is uploaded whole, then listed by compare-and-swap, so collectors on
    several machines may append to one live dataset."""
    from .generate import git_revision, library_versions
    from .manifest import read_manifest
    from .shards import ShardWriter

    out_dir = open_root(out_dir)
    if out_dir.is_local:
        (out_dir.path / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    ensure_manifest(out_dir, recipe, settings)
    mine = [e for e in read_manifest(out_dir).shards if e.extra.get("worker") == worker]
    k = len(mine)
    n = sum(e.extra.get("episodes", 0) for e in mine)
    next_index = max((e.first_index + e.samples for e in mine), default=worker * INDEX_STRIDE)
    t0 = time.time()
    total = 0
    while (not episodes or n < episodes) and (not stop_after_s or time.time() - t0 < stop_after_s):
        rollouts.refresh_policy()
        name = shard_name(worker, k)
        if out_dir.is_local:
            (out_dir.path / SHARD_DIR / (name + ".partial")).unlink(missing_ok=True)
        prov = {"kind": "dagger", "recipe_hash": read_manifest(out_dir).recipe_hash, "worker": str(worker),
                "checkpoint_step": str(rollouts.checkpoint_step), "git_revision": git_revision(),
                "renderer": rollouts.renderer_name,
                "library_versions": ",".join(f"{a}={b}" for a, b in sorted(library_versions().items()))}
        count, eps = 0, 0
        with ShardWriter.to_root(out_dir, shard_rel(name), prov) as writer:
            while eps < settings.episodes_per_shard and (not episodes or n + eps < episodes):
                count += rollouts.episode(n + eps, next_index + count, writer)
                eps += 1
        add_shard(out_dir, ShardEntry(name, count, writer.sha256, next_index,
                                      {"worker": worker, "episodes": eps, "checkpoint_step": rollouts.checkpoint_step}))
        if log is not None:
            log(f"worker {worker} wrote {name}: {eps} episodes, {count} samples "
                f"(checkpoint step {rollouts.checkpoint_step})")
        next_index += count
        total += count
        n += eps
        k += 1
    return total


# ------------------------------------------------------------------------------ command line


def configure_parser(p) -> None:
    """The collector's arguments (``cnstrain dagger``; ``cnsdata dagger`` only points there)."""
    p.add_argument("--run", required=True, help="cnstrain fit run directory whose checkpoints act, "
                                                "or an exported policy folder (cnstrain export)")
    p.add_argument("--out", required=True, help="DAgger dataset directory, or object-store URL (s3://bucket/prefix), created or extended")
    p.add_argument("--recipe", default="recipes/data/tiny.toml", help="data recipe for scenes/poses/camera, with an optional [dagger] table")
    p.add_argument("--workers", type=int, default=1, help="collector processes")
    p.add_argument("--episodes", type=int, default=0, help="episodes per worker (0: until stopped)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after about this long (0: no limit)")
    add_set_argument(p)
    add_storage_argument(p)


def run(args) -> int:
    raise UserError("rolling out a policy needs torch: the collector is `cnstrain dagger` (same arguments)")
