"""Dataset generation speed: pairs per second at 128, 224 and 512 px with 1 and 2 workers, and
the share of worker time spent inside the renderer. "speed-up" is wall clock, pool start-up
included; "steady speed-up" compares pairs per second of worker time (start-up excluded).

Targets (docs/performance.md): everything but rendering at most 15 % of wall time; 2 workers
at least 1.7x one worker. Run: .venv/bin/python benchmarks/bench_generate.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from cnsdata.dataset.generate import generate
from cnsdata.dataset.recipe import load_data_recipe

ROOT = Path(__file__).resolve().parents[1]


def run(px: int, workers: int, shards: int, per_shard: int, per_scene: int, tmp: Path, codec: str = "png") -> dict:
    recipe = load_data_recipe(
        ROOT / "recipes/data/tiny.toml",
        {"camera": {"width": px, "height": px}, "scene": {"max_objects": 6},
         "output": {"num_shards": shards, "samples_per_shard": per_shard, "samples_per_scene": per_scene, "codec": codec}},
    )
    out = tmp / f"g-{px}-{workers}-{per_scene}-{codec}"
    shutil.rmtree(out, ignore_errors=True)
    import contextlib
    import io

    from cnsdata.dataset.generate import ShardStats

    stats = ShardStats()
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        generate(recipe, out, workers=workers, progress=False, stats=stats)
    wall = time.perf_counter() - t
    pairs = shards * per_shard
    # Steady state: pairs per second of worker time, times the workers (pool start-up excluded).
    steady = pairs / (stats.wall_s / workers)
    other = stats.wall_s - stats.render_s - stats.assemble_s - stats.load_s
    return {"pairs": pairs, "wall": wall, "pairs_per_s": pairs / wall, "steady": steady, "render_share": stats.render_s / stats.wall_s,
            "assemble_ms": stats.assemble_s / stats.scenes * 1e3, "load_ms": stats.load_s / stats.scenes * 1e3,
            "other_ms": other / pairs * 1e3, "render_ms": stats.render_s / pairs * 1e3}


def breakdown(r: dict) -> str:
    return f" {r['assemble_ms']:>18.1f} {r['load_ms']:>14.1f} {r['render_ms']:>15.2f} {r['other_ms']:>14.2f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer pairs (noisier)")
    a = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; renderer pybullet TinyRenderer")
    tmp = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    sizes = {128: (8, 64), 224: (8, 32), 512: (8, 8)}  # shards, pairs per shard (pool start-up included)
    # Warm-up: fills the per-user caches (mesh hulls, procedural textures) that every later
    # build finds, so the rows below are the steady state of a machine that has built before.
    run(128, 1, 8, 64, 4, tmp)  # the most scenes any row below draws (the same ones)
    print("per scene: assembly (drawing + physics settling) and load (visual bodies, textures into the renderer);"
          " per pair: render calls and everything else (pose sampling, labels, encoding, writing); 1 worker")
    print(f"{'px':>4} {'pairs/scene':>11} {'codec':>5} {'1 worker pairs/s':>17} {'2 workers pairs/s':>18} {'speed-up':>9} {'steady speed-up':>16} {'render share (1w)':>18} {'not rendering':>14}"
          f" {'assembly ms/scene':>18} {'load ms/scene':>14} {'render ms/pair':>15} {'other ms/pair':>14}")
    for px, (shards, per_shard) in sizes.items():
        if a.quick:
            per_shard //= 2
        for per_scene, codec in ((4, "png"), (per_shard, "png"), (per_shard, "jpeg")):
            one = run(px, 1, shards, per_shard, per_scene, tmp, codec)
            two = run(px, 2, shards, per_shard, per_scene, tmp, codec)
            print(f"{px:>4} {per_scene:>11} {codec:>5} {one['pairs_per_s']:>17.1f} {two['pairs_per_s']:>18.1f} {two['pairs_per_s'] / one['pairs_per_s']:>8.2f}x "
                  f"{two['steady'] / one['steady']:>15.2f}x {one['render_share']:>17.0%} {1 - one['render_share']:>13.0%}{breakdown(one)}")
    # The shipped recipes' settings: cpu-128 (128 px jpeg, 10 pairs per scene) and paper
    # (512 px jpeg, 16 pairs per scene).
    for name, px, shards, per_shard, per_scene in (("cpu-128", 128, 8, 60, 10), ("paper", 512, 4, 16, 16)):
        if a.quick:  # fewer pairs, still whole scenes per shard (a shard never splits a scene)
            per_shard = max(per_scene, per_shard // 2 // per_scene * per_scene)
        one = run(px, 1, shards, per_shard, per_scene, tmp, "jpeg")
        two = run(px, 2, shards, per_shard, per_scene, tmp, "jpeg")
        print(f"{px:>4} {per_scene:>11} {'jpeg':>5} {one['pairs_per_s']:>17.1f} {two['pairs_per_s']:>18.1f} {two['pairs_per_s'] / one['pairs_per_s']:>8.2f}x "
              f"{two['steady'] / one['steady']:>15.2f}x {one['render_share']:>17.0%} {1 - one['render_share']:>13.0%}{breakdown(one)}  ({name} settings)")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
