"""cnsdata validate on 10,000 samples (target: well under a minute on 2 cores).

Builds a 10,000-sample dataset at 64 px once (cached under /tmp), then times validate with 1
and 2 processes. Run: .venv/bin/python benchmarks/bench_validate.py [--samples N]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from cnsdata.dataset.generate import generate
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.dataset.validate import validate

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--px", type=int, default=128)
    a = ap.parse_args()
    per_shard = 100
    out = Path(f"/tmp/bench-validate-{a.samples}-{a.px}")
    recipe = load_data_recipe(ROOT / "recipes/data/tiny.toml", {
        "camera": {"width": a.px, "height": a.px},
        "output": {"num_shards": a.samples // per_shard, "samples_per_shard": per_shard, "samples_per_scene": 20, "codec": "jpeg"}})
    t = time.perf_counter()
    generate(recipe, out, workers=2, progress=False)
    print(f"dataset {out}: {a.samples} samples at {a.px} px, jpeg (built or verified in {time.perf_counter() - t:.0f} s)")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    for workers in (1, 2):
        t = time.perf_counter()
        r = validate(out, workers=workers)
        dt = time.perf_counter() - t
        print(f"validate, {workers} process(es): {dt:.1f} s for {r['samples_checked']} samples "
              f"({r['samples_checked'] / dt:.0f} samples/s), ok = {r['ok']}")


if __name__ == "__main__":
    main()
