"""Dataset generation speed: pairs per second at 128, 224 and 512 px with 1 and 2 workers, and
the share of worker time spent inside the renderer.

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

from cnsdata.generate import generate
from cnsdata.recipe import load_data_recipe

ROOT = Path(__file__).resolve().parents[1]


def run(px: int, workers: int, shards: int, per_shard: int, per_scene: int, tmp: Path) -> dict:
    recipe = load_data_recipe(
        ROOT / "recipes/data/tiny.toml",
        {"camera": {"width": px, "height": px}, "scene": {"max_objects": 6},
         "output": {"num_shards": shards, "samples_per_shard": per_shard, "samples_per_scene": per_scene, "codec": "png"}},
    )
    out = tmp / f"g-{px}-{workers}-{per_scene}"
    shutil.rmtree(out, ignore_errors=True)
    import contextlib
    import io

    buf = io.StringIO()
    t = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        generate(recipe, out, workers=workers, progress=False)
    wall = time.perf_counter() - t
    line = buf.getvalue()
    share = float(line.split("renderer ")[1].split("%")[0]) / 100
    return {"pairs": shards * per_shard, "wall": wall, "pairs_per_s": shards * per_shard / wall, "render_share": share}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer pairs (noisier)")
    a = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; renderer pybullet TinyRenderer")
    tmp = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    sizes = {128: (8, 64), 224: (8, 32), 512: (8, 8)}  # shards, pairs per shard (pool start-up included)
    print(f"{'px':>4} {'pairs/scene':>11} {'1 worker pairs/s':>17} {'2 workers pairs/s':>18} {'speed-up':>9} {'render share (1w)':>18} {'not rendering':>14}")
    for px, (shards, per_shard) in sizes.items():
        if a.quick:
            per_shard //= 2
        for per_scene in (4, per_shard):
            one = run(px, 1, shards, per_shard, per_scene, tmp)
            two = run(px, 2, shards, per_shard, per_scene, tmp)
            print(f"{px:>4} {per_scene:>11} {one['pairs_per_s']:>17.1f} {two['pairs_per_s']:>18.1f} {two['pairs_per_s'] / one['pairs_per_s']:>8.2f}x "
                  f"{one['render_share']:>17.0%} {1 - one['render_share']:>13.0%}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
