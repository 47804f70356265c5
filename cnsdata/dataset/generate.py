"""``cnsdata generate RECIPE --out DIR``: build a dataset of MCAP shards, deterministically.

A dataset is ``num_shards`` independent work units. Shard k holds samples
``[k S, (k + 1) S)``; consecutive groups of ``samples_per_scene`` samples share a scene. Every
random draw derives from (recipe seed, purpose, scene or sample index) by the seed scheme of
:mod:`cnsdata.sim.draw`, so a shard's bytes depend on the recipe and the code only: not on the
number of workers, the engine, the order shards finish in, or earlier interrupted runs.

Run again on the same directory, the command verifies the finished shards (sha256 against the
manifest), rebuilds the rest and ends with the dataset an uninterrupted run would have made;
when everything is there it says so and does nothing. A directory built from another recipe
is refused.

``--out`` may be an object-store URL (``s3://bucket/prefix``): each worker (a local process or
a Ray task on any node) uploads its finished shards whole and the command lists them in the
manifest by compare-and-swap (:mod:`cnsdata.storage`); the shards and the manifest are the
bytes a local build writes. There a finished shard is one that is listed and whose object
exists: objects are never torn, and ``cnsdata validate`` checks their bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing as mp
import platform
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..config import add_set_argument
from ..errors import UserError
from ..fileio import file_sha256
from ..storage import add_storage_argument, open_root, parse_storage_options
from ..geometry import normalized_label, relative_pose
from ..sim.draw import SCENE_ATTEMPTS, NoVisibleScene, draw_pair, draw_scene, redraw_scenes, rng_for, scene_split
from .manifest import MANIFEST, SHARD_DIR, Manifest, ShardEntry, add_shard, create_manifest, read_manifest, shard_rel
from .recipe import DataRecipe, load_data_recipe, recipe_from_dict
from .shards import Sample, ShardWriter, depth_stride_view, encode_image

RENDERER_NAMES = {"tiny": "pybullet-tinyrenderer", "egl": "pybullet-egl"}


def pair_label(recipe: DataRecipe, T_world_des: np.ndarray, T_world_cur: np.ndarray, d_star: float, K) -> np.ndarray:
    """The stored label: normalised PBVS of the pair, for the canonical camera."""
    return normalized_label(relative_pose(T_world_des, T_world_cur), d_star, None if recipe.camera.canonical else K)


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.mcap"


@functools.lru_cache(maxsize=1)
def library_versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "cnsv2-pipeline": __version__}  # cached: asked once per shard
    for dist in ("numpy", "scipy", "pybullet", "trimesh", "opencv-python-headless", "isal", "mcap", "protobuf"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "absent"
    return out


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """HEAD of the checkout the package runs from, or "unknown" outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


# ------------------------------------------------------------------------------ one shard


@dataclass
class ShardStats:
    samples: int = 0
    scenes: int = 0
    wall_s: float = 0.0
    render_s: float = 0.0
    assemble_s: float = 0.0  # drawing and settling scenes (physics)
    load_s: float = 0.0  # building scenes in the renderer (visual bodies, textures)
    rejections: dict = dataclasses.field(default_factory=dict)


class _TimedRenderer:
    """Wraps a renderer and accumulates the time spent inside ``render``."""

    def __init__(self, renderer):
        self._r = renderer
        self.seconds = 0.0

    def render(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return self._r.render(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t

    def __getattr__(self, name):
        return getattr(self._r, name)


class ShardBuilder:
    """Owns one renderer and the loaded catalog; builds shards of one recipe in a process."""

    def __init__(self, recipe: DataRecipe, revision: str | None = None):
        from ..sim.catalog import load_catalog
        from ..sim.render import Renderer

        self.recipe = recipe
        self.revision = revision or git_revision()
        self.catalog = load_catalog(recipe.scene.catalog)
        self.renderer = Renderer(recipe.camera.width, recipe.camera.height, engine=recipe.renderer)

    def close(self):
        self.renderer.close()

    def provenance(self, k: int) -> dict:
        r = self.recipe
        return {
            "recipe_hash": r.hash,
            "recipe_name": r.name,
            "package_version": __version__,
            "git_revision": self.revision,
            "renderer": self.renderer.name,
            "library_versions": ",".join(f"{a}={b}" for a, b in sorted(library_versions().items())),
            "seed": str(r.seed),
            "shard": str(k),
        }

    def build(self, k: int, out_dir) -> tuple[ShardEntry, ShardStats]:
        """Write shard k into the dataset root ``out_dir`` (a folder, a URL or a root)."""
        r = self.recipe
        S, per_scene = r.output.samples_per_shard, r.output.samples_per_scene
        stats = ShardStats()
        t0 = time.perf_counter()
        timed = _TimedRenderer(self.renderer)
        with ShardWriter.to_root(out_dir, shard_rel(shard_name(k)), self.provenance(k)) as writer:
            for first in range(k * S, (k + 1) * S, per_scene):
                spec, samples = self._scene_samples(first, per_scene, timed, stats)
                writer.add_scene(spec.scene_id, spec.to_dict())
                for sample in samples:
                    writer.add(sample)
        stats.samples = S
        stats.wall_s = time.perf_counter() - t0
        stats.render_s = timed.seconds
        return ShardEntry(shard_name(k), S, writer.sha256, k * S), stats

    def _scene_samples(self, first: int, count: int, renderer, stats: ShardStats):
        """One scene and its ``count`` samples. A scene in which some pair finds no visible
        pose pair (e.g. a single tiny object) is redrawn from a derived seed."""
        r = self.recipe
        scene_index = first // r.output.samples_per_scene
        split = scene_split(r.seed, r.split_weights, scene_index)
        scene_id = f"scene-{scene_index:07d}"

        def attempt(a: int):
            times: dict = {}
            spec = draw_scene(rng_for(r.seed, "scene", scene_index, attempt=a), self.catalog, r.scene, r.scene_scale,
                              split, scene_id, self.renderer, {self.catalog.name: self.catalog}, times)
            stats.assemble_s += times["assemble"]
            stats.load_s += times["load"]
            objects = spec.object_poses()  # shared by the scene's samples
            return spec, [self._sample(g, spec, split, renderer, stats, a, objects) for g in range(first, first + count)]

        def redrawn(_exc):
            stats.rejections["scenes_redrawn"] = stats.rejections.get("scenes_redrawn", 0) + 1

        try:
            spec, samples = redraw_scenes(attempt, redrawn)
        except NoVisibleScene as exc:
            raise UserError(f"{scene_id}: no visible pose pairs in {SCENE_ATTEMPTS} scene draws ({exc.last})") from None
        stats.scenes += 1
        return spec, samples

    def _sample(self, g: int, spec, split: str, renderer, stats: ShardStats, attempt: int, objects: dict) -> Sample:
        r = self.recipe
        lo, hi = r.camera.focal_scale
        focal = lo if hi == lo else float(rng_for(r.seed, "focal", g).uniform(lo, hi))
        K = r.camera.intrinsics(focal)
        pair = draw_pair(renderer, spec, rng_for(r.seed, "poses", g, attempt=attempt), r.poses, K,
                         depth=r.output.store_depth)
        for key, n in pair.rejections.items():
            stats.rejections[key] = stats.rejections.get(key, 0) + n
        T_des, T_cur, des, cur, d_star = pair.T_world_des, pair.T_world_cur, pair.desired, pair.current, pair.d_star
        label = pair_label(r, T_des, T_cur, d_star, K)
        codec = r.output.codec
        return Sample(
            index=g,
            sample_id=f"s{g:09d}",
            scene_id=spec.scene_id,
            split=split,
            d_star=d_star,
            label=label,
            T_world_des=T_des,
            T_world_cur=T_cur,
            K=K,
            codec=codec,
            desired_image=encode_image(des.rgb, codec, r.output.jpeg_quality),
            current_image=encode_image(cur.rgb, codec, r.output.jpeg_quality),
            desired_depth=None if des.depth is None else depth_stride_view(des.depth, r.output.depth_stride),
            current_depth=None if cur.depth is None else depth_stride_view(cur.depth, r.output.depth_stride),
            depth_encoding=r.output.depth_encoding,
            objects=objects,
        )


_BUILDERS: dict[str, ShardBuilder] = {}


def build_shard(recipe_dict: dict, k: int, out_dir, revision: str | None = None) -> tuple[dict, dict]:
    """Build shard k of a recipe (a plain function, so process pools and Ray can call it).
    ``out_dir``: the dataset folder, or its root (a :class:`cnsdata.storage.StoreRoot` travels
    with its storage options).

    ``revision`` is the git revision recorded in the shard (the coordinating process reads it
    once, so all shards of one build agree). The builder (renderer + catalog) is cached per
    process and recipe.
    """
    recipe = recipe_from_dict(recipe_dict)
    builder = _BUILDERS.get(recipe.hash)
    if builder is None or builder.revision != (revision or builder.revision):
        for old in _BUILDERS.values():
            old.close()
        _BUILDERS.clear()
        builder = _BUILDERS[recipe.hash] = ShardBuilder(recipe, revision)
    entry, stats = builder.build(k, open_root(out_dir))
    return dataclasses.asdict(entry), dataclasses.asdict(stats)


# ------------------------------------------------------------------------------ a dataset


def _new_manifest(recipe: DataRecipe) -> Manifest:
    return Manifest(
        kind="offline",
        recipe=recipe.to_dict(),
        recipe_hash=recipe.hash,
        versions=library_versions(),
        git_revision=git_revision(),
        renderer=RENDERER_NAMES[recipe.renderer],
        planned_shards=recipe.output.num_shards,
    )


def plan(recipe: DataRecipe, out_dir) -> tuple[Manifest | None, list[int]]:
    """The existing manifest (if any) and the shards still to build; refuses another recipe.

    A shard is done when the manifest lists it and, in a folder, its file has the listed
    sha256; in a store, when its object exists (an object is written whole or not at all)."""
    root = open_root(out_dir)
    existing = None
    if root.exists(MANIFEST):
        existing = read_manifest(root)
        if existing.recipe_hash != recipe.hash:
            raise UserError(
                f"was built from a different recipe (hash {existing.recipe_hash[:12]}, this one "
                f"{recipe.hash[:12]}); choose another --out or delete the directory",
                out_dir,
            )
    present = None if root.is_local or existing is None else root.list_files(SHARD_DIR)
    pending = []
    for k in range(recipe.output.num_shards):
        entry = existing.shard(shard_name(k)) if existing else None
        if entry is not None:
            if present is not None and shard_name(k) in present:
                continue
            path = root.where(shard_rel(shard_name(k)))
            if root.is_local and path.is_file() and file_sha256(path) == entry.sha256:
                continue
        pending.append(k)
    return existing, pending


def generate(
    recipe: DataRecipe,
    out_dir: str | Path,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    stats: ShardStats | None = None,
) -> Manifest:
    """Build (or finish) the dataset of ``recipe`` in ``out_dir``; returns its manifest.

    ``stats``, when given, receives the totals of the shards built (samples, scenes, summed
    worker seconds, seconds inside the renderer, rejections). A write that fails (a full
    disk) is a :class:`UserError` of one line: the finished shards stay in the manifest and
    the same call resumes. ``out_dir``: a folder, an object-store URL, or a root
    (:func:`cnsdata.storage.open_root`, which carries storage options)."""
    root = open_root(out_dir)
    out_dir = root.path if root.is_local else root
    if root.is_local:
        (out_dir / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    existing, pending = plan(recipe, root)
    if not pending:
        m = existing
        print(f"cnsdata generate: {out_dir} is complete ({len(m.shards)} shards, {m.num_samples} samples); nothing to do")
        return m
    base = existing or _new_manifest(recipe)
    if existing is None:
        try:
            create_manifest(root, base)
        except OSError as exc:
            raise _write_failure(exc, out_dir, 0, recipe.output.num_shards) from None
    if root.is_local:
        for k in pending:  # leftovers of an interrupted run are rebuilt from scratch
            (out_dir / SHARD_DIR / (shard_name(k) + ".partial")).unlink(missing_ok=True)

    from tqdm import tqdm

    S = recipe.output.samples_per_shard
    bar = tqdm(
        total=len(pending) * S, unit="sample", desc=f"generate {recipe.name}", disable=not progress, dynamic_ncols=True
    )
    totals = stats if stats is not None else ShardStats()
    t0 = time.perf_counter()
    revision = git_revision()  # once per build: every shard of it records the same revision
    args = [(recipe.to_dict(), k, str(out_dir) if root.is_local else root, revision) for k in pending]
    done = recipe.output.num_shards - len(pending)
    try:
        for entry_d, stats_d in _run(args, workers, engine, ray_address):
            manifest = add_shard(root, ShardEntry(**entry_d))
            done += 1
            _add_stats(totals, ShardStats(**stats_d))
            bar.update(stats_d["samples"])
    except OSError as exc:  # a full disk, say: what is finished stays, the same command resumes
        raise _write_failure(exc, out_dir, done, recipe.output.num_shards) from None
    except UserError as exc:
        if root.is_local:
            raise
        # The store failed (unreachable past the retries, access refused): same promise.
        raise UserError(f"{exc}; {done} of {recipe.output.num_shards} shards are done and kept; "
                        "fix the cause and run the same command again to resume") from None
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    share = totals.render_s / totals.wall_s if totals.wall_s else 0.0
    rej = totals.rejections
    redraws = rej.get("tries", 0) - totals.samples
    print(
        f"cnsdata generate: wrote {len(pending)} shards, {totals.samples} samples, {totals.scenes} scenes "
        f"in {wall:.1f} s ({totals.samples / wall:.1f} samples/s, {workers} worker(s), engine {engine}); "
        f"renderer {share:.0%} of worker time; {redraws} pose redraws "
        f"(centre out of view {rej.get('center_out_of_view', 0)}, few object pixels {rej.get('few_object_pixels', 0)}, "
        f"blank {rej.get('blank_image', 0)}, scenes redrawn {rej.get('scenes_redrawn', 0)}); dataset {out_dir} holds {manifest.num_samples} samples"
    )
    return manifest


def _add_stats(totals: ShardStats, s: ShardStats) -> None:
    """Add one shard's statistics to the build's ``totals``."""
    totals.samples += s.samples
    totals.scenes += s.scenes
    totals.render_s += s.render_s
    totals.assemble_s += s.assemble_s
    totals.load_s += s.load_s
    totals.wall_s += s.wall_s
    for key, n in s.rejections.items():
        totals.rejections[key] = totals.rejections.get(key, 0) + n


def _write_failure(exc: OSError, out_dir: Path, done: int, planned: int) -> UserError:
    """The one line a failed write of the build (a worker's or the manifest's) ends with:
    what failed, on which file when the error names one, how many shards are finished (kept,
    and listed in the manifest), and that running the same command again resumes."""
    what = exc.strerror or str(exc)
    where = f" ({exc.filename})" if exc.filename else ""
    return UserError(f"writing the dataset failed: {what}{where}; {done} of {planned} shards are done and kept; "
                     "free space (or fix the cause) and run the same command again to resume", out_dir)


def _run(args: list[tuple], workers: int, engine: str, ray_address: str | None):
    if engine == "ray":
        yield from _run_ray(args, workers, ray_address)
    elif engine != "local":
        raise UserError(f"unknown engine {engine!r} (local or ray)")
    elif workers <= 1:
        try:
            for a in args:
                yield build_shard(*a)
        finally:
            for b in _BUILDERS.values():
                b.close()
            _BUILDERS.clear()
    else:
        # spawn: each worker starts clean and owns one pybullet client.
        from ..sim._pybullet import quiet_worker

        with mp.get_context("spawn").Pool(workers, initializer=quiet_worker) as pool:
            yield from pool.imap_unordered(_build_shard_star, args)


def _build_shard_star(a):
    return build_shard(*a)


def _run_ray(args, workers: int, ray_address: str | None):
    try:
        import ray
    except ImportError:
        raise UserError("--engine ray needs Ray: pip install 'cnsv2-pipeline[ray]'") from None
    started = False
    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(build_shard)
        futures = [remote.remote(*a) for a in args]
        while futures:
            done, futures = ray.wait(futures, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------ command line


def configure_parser(p) -> None:
    p.add_argument("recipe", help="data recipe (TOML), e.g. recipes/data/tiny.toml")
    p.add_argument("--out", required=True, help="dataset directory, or object-store URL (s3://bucket/prefix), to create or finish")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--engine", choices=["local", "ray"], default="local", help="local process pool or Ray tasks")
    p.add_argument("--ray-address", default=None, help="address of an existing Ray cluster (engine ray)")
    add_set_argument(p)
    add_storage_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    recipe = load_data_recipe(args.recipe, sets=args.set)
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    out = open_root(args.out, parse_storage_options(args.storage_option))
    generate(recipe, out, args.workers, args.engine, args.ray_address, progress=not args.no_progress)
    return 0
