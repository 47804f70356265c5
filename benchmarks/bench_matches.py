"""What ground-truth matches cost the loader: samples per second with and without them.

    .venv/bin/python benchmarks/bench_matches.py [--root /tmp/cnsv2-bench-matches] [--repeats 3]

Builds once, under ``--root``, a 128 px jpeg dataset of 200 pairs (the servo recipes' output
settings: 16-bit depth at every 4th pixel) and a copy of it without depth, then reads each with
an in-process ShardStream + StreamLoader (0 workers, batch 16, CRCs checked) in interleaved
rounds, best of ``--repeats``:

* ``no depth``: the dataset without depth, no matches (what training without the matching
  loss reads);
* ``depth, no matches``: the dataset with depth, depth not read (its larger chunks are
  still decompressed);
* ``depth + matches``: depth read and the 8 x 8 grid's matches computed per sample;

and the time of ``coarse_matches`` alone per sample. Ratios are side by side in one run (the
machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build(root: Path) -> dict[str, Path]:
    from cnsdata.dataset.generate import generate
    from cnsdata.dataset.recipe import load_data_recipe

    base = {"camera": {"width": 128, "height": 128}, "output": {"codec": "jpeg", "samples_per_scene": 10,
                                                                 "samples_per_shard": 50, "num_shards": 4},
            "split_weights": [1.0, 0.0, 0.0]}
    out = {}
    for name, depth in (("nodepth", False), ("depth", True)):
        over = {**base, "output": {**base["output"], "store_depth": depth,
                                   **({"depth_encoding": "16UC1", "depth_stride": 4} if depth else {})}}
        d = root / name
        generate(load_data_recipe(REPO / "recipes/data/tiny.toml", over), d, progress=False)
        out[name] = d
    return out


def rate(path: Path, matches) -> float:
    from cnstrain.data import LoaderConfig, ShardStream, StreamLoader

    cfg = LoaderConfig(datasets=(str(path),), batch_size=16, image_size=(128, 128), seed=0, matches=matches)
    loader = StreamLoader(ShardStream(cfg, "train", 0, 1), 0)
    t0, n = time.perf_counter(), 0
    for batch in loader:
        n += batch["label"].shape[0]
    return n / (time.perf_counter() - t0)


def matches_alone(path: Path, reps: int = 200) -> float:
    """Microseconds of coarse_matches per sample (depth already decoded)."""
    from cnsdata.dataset.shards import read_shard
    from cnsdata.geometry import relative_pose
    from cnsdata.geometry.correspondence import coarse_matches

    s = next(read_shard(sorted((path / "shards").glob("*.mcap"))[0], decode_images=False))
    T = relative_pose(s.T_world_des, s.T_world_cur)
    t0 = time.perf_counter()
    for _ in range(reps):
        coarse_matches(s.current_depth, s.desired_depth, s.K, s.K, T, (8, 8))
    return (time.perf_counter() - t0) / reps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="/tmp/cnsv2-bench-matches")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    paths = build(Path(a.root))
    rows = {"no depth": (paths["nodepth"], None), "depth, no matches": (paths["depth"], None),
            "depth + matches": (paths["depth"], (8, 8))}
    best = {k: 0.0 for k in rows}
    for _ in range(a.repeats):
        for k, (p, m) in rows.items():
            best[k] = max(best[k], rate(p, m))
    base = best["no depth"]
    print("loader, 0 workers, 128 px jpeg, batch 16 (best of %d interleaved rounds)" % a.repeats)
    print(f"{'':20s} {'samples/s':>10s} {'x no depth':>11s}")
    for k, v in best.items():
        print(f"{k:20s} {v:10.0f} {v / base:11.2f}")
    print(f"coarse_matches alone: {matches_alone(paths['depth']):.0f} us per sample (8 x 8 grid)")


if __name__ == "__main__":
    main()
