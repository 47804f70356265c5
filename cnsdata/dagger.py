"""``cnsdata dagger --run RUN --out DIR``: DAgger shards from rolling out a training run's policy.

The paper trains with two sampling processes: the offline one (``cnsdata generate``) and this
one, which rolls out the policy being trained so the data covers the states it actually
visits, each relabelled by the expert (PBVS on the true pose).

Each collector worker w runs episodes n = 0, 1, 2, ...; episode (w, n) draws its scene and its
desired/initial pose pair like the offline data, from ``SeedSequence(seed, (DAGGER, w, n))``.
At every step the current image is rendered and becomes a sample (both images, K, d*, poses,
the expert's normalised label and the episode fields); then the camera moves by the mix
``beta * v_expert + (1 - beta) * v_policy`` (gain and dt as the benchmark), except that the
expert takes over on abnormal poses (camera below the ground, scene centre out of view, too
far). Episodes end on convergence, on a failure the expert cannot mend, or at the step limit.

``beta`` follows a schedule in the training step of the checkpoint in use (recorded per
sample). Before each episode the worker loads the run's latest complete checkpoint if a newer
one appeared. Shards hold whole episodes, are written atomically like offline shards and are
added to the DAgger dataset's manifest under its lock, so a trainer reading it never sees an
unfinished shard; killing a collector loses at most the shard it was writing. Given the
checkpoint and the seed, a shard's content is deterministic.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .config import add_set_argument, apply_overrides, from_dict, read_toml, recipe_hash
from .errors import UserError
from .geometry import integrate_velocity, pose_errors
from .manifest import SHARD_DIR, Manifest, ShardEntry, add_shard, locked, manifest_path, write_manifest
from .recipe import DataRecipe

DAGGER_PURPOSE = 10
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
    gain: float = 2.0
    """Closed-loop gain (the benchmark's)."""
    dt: float = 0.02
    """Integration step in seconds (1/50 s, the benchmark's)."""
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
        from .errors import ConfigError

        raise ConfigError("key 'dagger': expected a table", path)
    return from_dict(DataRecipe, data, path), from_dict(DaggerSettings, dagger, path, prefix="dagger.")


class Collector:
    """One worker: a renderer, the catalog, the current policy; writes DAgger shards."""

    def __init__(self, run_dir: Path, out_dir: Path, recipe: DataRecipe, settings: DaggerSettings, worker: int):
        from .catalog import load_catalog
        from .render import Renderer

        self.run_dir, self.out_dir, self.recipe, self.settings, self.worker = run_dir, out_dir, recipe, settings, worker
        self.catalog = load_catalog(recipe.scene.catalog)
        self.renderer = Renderer(recipe.camera.width, recipe.camera.height, engine=recipe.renderer)
        self.policy = None
        self.checkpoint_step = -1

    def close(self):
        self.renderer.close()

    def refresh_policy(self, wait_s: float = 600.0) -> None:
        """Load the latest complete checkpoint if it is newer than the one in use (waits for
        the first one)."""
        from cnstrain.checkpoint import latest_checkpoint, step_of
        from cnstrain.policy import NeuralPolicy

        deadline = time.time() + wait_s
        while True:
            ckpt = latest_checkpoint(self.run_dir)
            if ckpt is not None:
                break
            if self.policy is not None:
                return
            if time.time() > deadline:
                raise UserError("no complete checkpoint appeared", self.run_dir)
            time.sleep(0.5)
        step = step_of(ckpt)
        if step > self.checkpoint_step:
            if self.policy is None:
                import torch

                # One intra-op thread: the collector shares the machine with the trainer, and
                # two thread pools spinning on the same cores slow both down severalfold.
                torch.set_num_threads(1)
            try:
                self.policy = NeuralPolicy.from_checkpoint(ckpt)
            except UserError:
                if self.policy is None:
                    raise
                return  # pruned while loading: keep the current one
            self.checkpoint_step = step

    def episode(self, n: int, first_index: int, writer) -> int:
        """Run episode n; add its samples to ``writer``; returns the number of samples."""
        from .generate import pair_label, scene_scale_of, scene_split
        from .policy import Observation, PBVSOracle
        from .sampling import VisibilityError, center_in_view, is_blank, sample_visible_pair
        from .scene import assemble_scene
        from .shards import Sample, depth_stride_view, encode_image

        r, st = self.recipe, self.settings
        ss = np.random.SeedSequence(st.seed, spawn_key=(DAGGER_PURPOSE, self.worker, n))
        rng = np.random.default_rng(ss)
        eid = f"w{self.worker:02d}-e{n:07d}"
        split = scene_split(r, self.worker * INDEX_STRIDE + n)
        K = r.camera.intrinsics(float(rng.uniform(*r.camera.focal_scale)) if not r.camera.canonical else 1.0)
        for _attempt in range(8):
            spec = assemble_scene(rng, self.catalog, r.scene, r.scene_scale, split, f"dagger-{eid}")
            self.renderer.load_scene(spec, {self.catalog.name: self.catalog})
            try:
                T_des, T_cur, (des, _), _ = sample_visible_pair(self.renderer, spec, rng, r.poses, K,
                                                                depth=r.output.store_depth)
                break
            except VisibilityError:
                continue
        else:
            return 0
        writer.add_scene(spec.scene_id, spec.to_dict())
        center = np.asarray(spec.center, dtype=np.float64)
        d_star = scene_scale_of(T_des, center)
        des_bytes = encode_image(des.rgb, r.output.codec, r.output.jpeg_quality)
        beta = st.beta(self.checkpoint_step)
        expert = PBVSOracle()
        objects = spec.object_poses()
        count = 0
        for step in range(st.max_steps):
            cur = self.renderer.render(T_cur, K, spec.light_for("current"), depth=r.output.store_depth)
            if is_blank(cur.rgb):
                break  # the camera sees nothing (against a surface, or past the scene): no sample, episode over
            label = pair_label(r, T_des, T_cur, d_star, K)
            obs = Observation(cur.rgb, des.rgb, K, d_star, T_cur, T_des)
            v_expert = expert.act(obs)
            abnormal = (
                T_cur[2, 3] <= 0.01 * d_star
                or not center_in_view(T_cur, K, center)
                or np.linalg.norm(T_cur[:3, 3] - center) > st.too_far * d_star
            )
            if abnormal:
                v, expert_acted = v_expert, True
            else:
                v_policy = self.policy.act(obs)
                v, expert_acted = beta * v_expert + (1.0 - beta) * v_policy, beta >= 1.0
            writer.add(
                Sample(
                    index=first_index + count,
                    sample_id=f"d{first_index + count:012d}",
                    scene_id=spec.scene_id,
                    split=split,
                    d_star=d_star,
                    label=label,
                    T_world_des=T_des,
                    T_world_cur=T_cur,
                    K=K,
                    codec=r.output.codec,
                    desired_image=des_bytes,
                    current_image=encode_image(cur.rgb, r.output.codec, r.output.jpeg_quality),
                    desired_depth=None if des.depth is None else depth_stride_view(des.depth, r.output.depth_stride),
                    current_depth=None if cur.depth is None else depth_stride_view(cur.depth, r.output.depth_stride),
                    depth_encoding=r.output.depth_encoding,
                    objects=objects,
                    episode={
                        "episode": eid,
                        "step": step,
                        "beta": beta,
                        "expert_acted": bool(expert_acted),
                        "checkpoint_step": int(self.checkpoint_step),
                        "worker": self.worker,
                    },
                )
            )
            count += 1
            te, re = pose_errors(T_des, T_cur)
            if te < st.converged_translation * d_star and re < st.converged_rotation_deg:
                break
            T_cur = integrate_velocity(T_cur, st.gain * v, st.dt)
            if not np.all(np.isfinite(T_cur)):
                break
        return count


def _shard_name(worker: int, k: int) -> str:
    return f"dagger-w{worker:02d}-{k:06d}.mcap"


def _ensure_manifest(out_dir: Path, recipe: DataRecipe, settings: DaggerSettings) -> None:
    from .generate import RENDERER_NAMES, git_revision, library_versions

    with locked(out_dir):
        if manifest_path(out_dir).exists():
            return
        d = recipe.to_dict()
        d["dagger"] = dataclasses.asdict(settings)
        write_manifest(
            out_dir,
            Manifest(kind="dagger", recipe=d, recipe_hash=recipe_hash(d), versions=library_versions(),
                     git_revision=git_revision(), renderer=RENDERER_NAMES[recipe.renderer], planned_shards=None),
        )


def collect(run_dir, out_dir, recipe: DataRecipe, settings: DaggerSettings, worker: int = 0, episodes: int = 0,
            stop_after_s: float = 0.0, quiet: bool = False) -> int:
    """Worker ``worker``'s loop: episodes until ``episodes`` (0: no limit) or ``stop_after_s``.
    Resumes after the shards it already wrote. Returns the samples written."""
    from .generate import git_revision, library_versions
    from .manifest import read_manifest
    from .shards import ShardWriter

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    (out_dir / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    _ensure_manifest(out_dir, recipe, settings)
    mine = [e for e in read_manifest(out_dir).shards if e.extra.get("worker") == worker]
    k = len(mine)
    n = sum(e.extra.get("episodes", 0) for e in mine)
    next_index = max((e.first_index + e.samples for e in mine), default=worker * INDEX_STRIDE)
    col = Collector(run_dir, out_dir, recipe, settings, worker)
    t0 = time.time()
    total = 0
    try:
        while (not episodes or n < episodes) and (not stop_after_s or time.time() - t0 < stop_after_s):
            col.refresh_policy()
            name = _shard_name(worker, k)
            (out_dir / SHARD_DIR / (name + ".partial")).unlink(missing_ok=True)
            prov = {"kind": "dagger", "recipe_hash": read_manifest(out_dir).recipe_hash, "worker": str(worker),
                    "checkpoint_step": str(col.checkpoint_step), "git_revision": git_revision(),
                    "renderer": col.renderer.name, "library_versions": ",".join(f"{a}={b}" for a, b in sorted(library_versions().items()))}
            count, eps = 0, 0
            with ShardWriter(out_dir / SHARD_DIR / name, prov) as writer:
                while eps < settings.episodes_per_shard and (not episodes or n + eps < episodes):
                    count += col.episode(n + eps, next_index + count, writer)
                    eps += 1
            add_shard(out_dir, ShardEntry(name, count, writer.sha256, next_index,
                                          {"worker": worker, "episodes": eps, "checkpoint_step": col.checkpoint_step}))
            if not quiet:
                print(f"cnsdata dagger: worker {worker} wrote {name}: {eps} episodes, {count} samples (checkpoint step {col.checkpoint_step})", flush=True)
            next_index += count
            total += count
            n += eps
            k += 1
    finally:
        col.close()
    return total


def _collect_star(a):
    return collect(*a)


def configure_parser(p) -> None:
    p.add_argument("--run", required=True, help="cnstrain fit run directory whose checkpoints act")
    p.add_argument("--out", required=True, help="DAgger dataset directory (created or extended)")
    p.add_argument("--recipe", default="recipes/data/tiny.toml", help="data recipe for scenes/poses/camera, with an optional [dagger] table")
    p.add_argument("--workers", type=int, default=1, help="collector processes")
    p.add_argument("--episodes", type=int, default=0, help="episodes per worker (0: until stopped)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after about this long (0: no limit)")
    add_set_argument(p)


def run(args) -> int:
    recipe, settings = load_dagger_recipe(args.recipe, args.set)
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    if not Path(args.run).is_dir():
        raise UserError("no such run directory", args.run)
    jobs = [(args.run, args.out, recipe, settings, w, args.episodes, args.seconds) for w in range(args.workers)]
    if args.workers == 1:
        total = collect(*jobs[0])
    else:
        from ._pybullet import quiet_worker

        with mp.get_context("spawn").Pool(args.workers, initializer=quiet_worker) as pool:
            total = sum(pool.map(_collect_star, jobs))
    print(f"cnsdata dagger: {total} samples written to {args.out}")
    return 0
