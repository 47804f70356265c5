"""Render time per frame and the cost of everything else per pair (assembly, settling, sampling).

    .venv/bin/python benchmarks/bench_render.py [--scenes 30] [--sizes 128 224 512] [--engine tiny]

Prints one table; the figures and the machine go into docs/performance.md. Each scene is
assembled from its own seed at the default recipe, loaded into the renderer and one visible
pair is sampled and rendered (segmentation on, as the visibility check needs it). The table
is the warm steady state (hulls and textures cached); the cold cost is printed first.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cnsdata.geometry import Intrinsics
from cnsdata.sim.render import Renderer
from cnsdata.sim.sampling import PoseConfig, hemisphere_pose_pair, sample_visible_pair
from cnsdata.sim.scene import SceneConfig, assemble_scene


def bench(size: int, n_scenes: int, engine: str, seed: int) -> dict:
    K = Intrinsics.canonical(size)
    cfg, pcfg = SceneConfig(), PoseConfig()
    t = {"assemble": 0.0, "hulls": 0.0, "settle": 0.0, "load": 0.0, "pose": 0.0, "pair": 0.0,
         "render": 0.0, "render_rgb": 0.0}
    frames = tries = 0
    with Renderer(size, size, engine) as r:
        for i in range(n_scenes):
            scene_rng, pose_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, i]).spawn(2))
            t0 = time.perf_counter()
            spec = assemble_scene(scene_rng, cfg.catalog, cfg, 1.0, "train", str(i), timings=t)
            t1 = time.perf_counter()
            r.load_scene(spec)
            t2 = time.perf_counter()
            # Time the renders inside the sampler by wrapping the renderer's method.
            render, spent = r.render, [0.0, 0]

            def timed(*a, **k):
                s = time.perf_counter()
                out = render(*a, **k)
                spent[0] += time.perf_counter() - s
                spent[1] += 1
                return out

            r.render = timed
            T_des, T_cur, _, rej = sample_visible_pair(r, spec, pose_rng, pcfg, K)
            t3 = time.perf_counter()
            r.render = render
            t["assemble"] += t1 - t0
            t["load"] += t2 - t1
            t["pair"] += t3 - t2
            t["render"] += spent[0]
            frames += spent[1]
            tries += rej["tries"]
            s = time.perf_counter()
            r.render(T_des, K, spec.light)  # rgb only, as a generator without checks would
            t["render_rgb"] += time.perf_counter() - s
        rng = np.random.default_rng(seed)
        s = time.perf_counter()
        for _ in range(1000):
            hemisphere_pose_pair(rng, pcfg, np.zeros(3))
        t["pose"] = (time.perf_counter() - s) / 1000
    n = n_scenes
    return {"size": size, "frame_ms": 1e3 * t["render"] / frames, "frame_rgb_ms": 1e3 * t["render_rgb"] / n,
            "frames_per_pair": frames / n, "tries_per_pair": tries / n,
            "assemble_ms": 1e3 * t["assemble"] / n, "hulls_ms": 1e3 * t["hulls"] / n,
            "settle_ms": 1e3 * t["settle"] / n, "load_ms": 1e3 * t["load"] / n,
            "sample_overhead_ms": 1e3 * (t["pair"] - t["render"]) / n, "pose_us": 1e6 * t["pose"],
            "pair_ms": 1e3 * (t["assemble"] + t["load"] + t["pair"]) / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 224, 512])
    ap.add_argument("--engine", choices=("tiny", "egl"), default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, engine {args.engine}, {args.scenes} scenes per size")
    # Warm the process (first pybullet client, catalog load) and the on-disk caches (convex
    # hulls, procedural texture PNGs) with the same scenes at 64 px, so the table shows the
    # steady state of a long run; the cold cost is printed on its own.
    bench(64, 2, args.engine, seed=10_000)
    cold = bench(64, args.scenes, args.engine, args.seed)
    print(f"cold caches (first use of each mesh and texture): assemble {cold['assemble_ms']:.1f} ms "
          f"(hulls {cold['hulls_ms']:.1f}), load {cold['load_ms']:.1f} ms per scene")
    head = ("px", "frame ms", "rgb-only ms", "frames/pair", "tries/pair", "assemble ms", "(hulls", "settle)",
            "load ms", "sampler ms", "pose us", "pair ms", "non-render %")
    print(" | ".join(head))
    rows = []
    for size in args.sizes:
        b = bench(size, args.scenes, args.engine, args.seed)
        non_render = b["pair_ms"] - b["frame_ms"] * b["frames_per_pair"]
        print(" | ".join([
            f"{size}", f"{b['frame_ms']:.1f}", f"{b['frame_rgb_ms']:.1f}", f"{b['frames_per_pair']:.2f}",
            f"{b['tries_per_pair']:.2f}", f"{b['assemble_ms']:.1f}", f"{b['hulls_ms']:.1f}", f"{b['settle_ms']:.1f}",
            f"{b['load_ms']:.1f}", f"{b['sample_overhead_ms']:.2f}", f"{b['pose_us']:.0f}", f"{b['pair_ms']:.1f}",
            f"{100 * non_render / b['pair_ms']:.0f}"]))
        rows.append(b)
    # A scene is built once and shared by samples_per_scene pairs: the non-render share then.
    print("\nnon-render share of wall time when a scene serves S pairs (scene = assemble + load;"
          " pair = sampler overhead + its renders)")
    print("px | scene ms | pair render ms | pair other ms | S=1 | S=4 | S=16 | S=64")
    for b in rows:
        scene = b["assemble_ms"] + b["load_ms"]
        render = b["frame_ms"] * b["frames_per_pair"]
        other = b["sample_overhead_ms"]
        shares = [100 * (scene / S + other) / (scene / S + other + render) for S in (1, 4, 16, 64)]
        print(f"{b['size']} | {scene:.1f} | {render:.1f} | {other:.2f} | " + " | ".join(f"{x:.0f} %" for x in shares))


if __name__ == "__main__":
    main()
