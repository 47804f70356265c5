"""The shipped policy's speed where it runs: ``act()`` inside the closed loop of a benchmark set.

``bench_model.py`` times one forward on a fixed pair; a policy that aligns the pair
(``model.align_passes``) does more on some steps than on others (the quarter-turn search every
``search_every`` steps, a second pass when the tracked turn moves), and the ground-plane polish
costs what ECC needs to converge on the images it is given. This benchmark runs whole episodes
of a committed benchmark set with one or more policies, each as ``cnstrain eval`` runs it (an
exported policy with its card's Kalman filter, arrive threshold and confidence gate, so the
episodes are the evaluation's own), one torch thread and one OpenCV thread, and reports per
policy the mean wall time of ``act()`` per step (rendering, the loop and the Kalman filter are
not counted), the frames per second that makes, and where the time goes: the coarse matching and
alignment (``CNSNet._align``, or backbone and matcher without alignment), the refiner, the
polish, the controller and the rest (resize, denormalisation, gravity centres, the hybrid law).
The policies run one after the other on the same episodes, so on a shared machine run them in
one call and compare their ratios. Before and after the runs it times a reference matrix product
(:func:`reference_gflops`): a record of the machine's state, not a correction of the figures.

    .venv/bin/python benchmarks/bench_policy_loop.py                       # the shipped policy, 3 episodes of sim-v1-near
    .venv/bin/python benchmarks/bench_policy_loop.py --policy policies/cpu-P-wide1-plane \\
        --policy policies/cpu-P-near-error-short-plane --bench manifests/benchmarks/sim-v1-cns.json --episodes 0,1,2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

SHIPPED = "policies/cpu-P-wide1-plane"


class Timers:
    """Wall-clock totals of wrapped callables, by name, and their thread CPU time (``cpu``)."""

    def __init__(self):
        self.total = defaultdict(float)
        self.cpu = defaultdict(float)

    def wrap(self, owner, attr: str, key: str):
        import torch

        fn = getattr(owner, attr)
        if isinstance(fn, torch.nn.Module):  # a submodule: time its forward (called through __call__)
            owner, attr, fn = fn, "forward", fn.forward

        def timed(*args, **kwargs):
            t, c = time.perf_counter(), time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.total[key] += time.perf_counter() - t
                self.cpu[key] += time.thread_time() - c

        setattr(owner, attr, timed)


def time_policy(path: str, bench, episodes: list[int], renderer) -> dict:
    import cnstrain.model.network as network
    from cnstrain.evaluate.loop import run_episode
    from cnstrain.evaluate.policies import build_policy, card_spec

    policy = build_policy(card_spec(path, dt=bench.recipe.loop.dt))  # as `cnstrain eval` runs it: the card's settings
    inner = getattr(policy, "policy", policy)  # the NeuralPolicy inside the loop's Kalman wrapper
    model = inner.model
    timers = Timers()
    saved = {name: getattr(network, name) for name in ("plane_polish", "lucas_kanade_polish")}
    try:
        timers.wrap(network, "plane_polish", "polish")
        timers.wrap(network, "lucas_kanade_polish", "polish")
        if model.config.align_passes:
            timers.wrap(model, "_align", "matching")
        else:
            timers.wrap(model, "backbone", "matching")
            timers.wrap(model, "matcher", "matching")
        if getattr(model, "refiner", None) is not None:
            timers.wrap(model.refiner, "forward", "refiner")
        timers.wrap(model, "_control", "controller")
        timers.wrap(inner, "act", "act")
        steps, before = 0, cpu_ticks()
        for e in episodes:
            steps += run_episode(policy, bench.episodes[e], renderer, bench.recipe.loop).steps
        after = cpu_ticks()
    finally:
        for name, fn in saved.items():
            setattr(network, name, fn)
    ms = {k: v / steps * 1000 for k, v in timers.total.items()}
    ms["rest"] = ms["act"] - sum(v for k, v in ms.items() if k != "act")
    steal = None
    if before and after and sum(after) > sum(before):
        steal = (after[7] - before[7]) / (sum(after) - sum(before))
    return {"steps": steps, "ms": ms, "fps": 1000.0 / ms["act"], "cpu_ms": timers.cpu["act"] / steps * 1000,
            "steal": steal}


def cpu_ticks() -> list[int] | None:
    """The machine's CPU time counters (/proc/stat's first line: user, nice, system, idle, iowait,
    irq, softirq, steal, ...), None where there are none. Steal is time a virtual machine's CPUs
    waited for the host: on this project's shared 2-core machine the same steps have taken from
    49 to 79 ms in one half hour, and the steal share of a run and ``act()``'s thread CPU time
    beside its wall time tell a busy host from a slower step."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def reference_gflops(repeats: int = 7, calls: int = 400) -> float:
    """The machine's speed right now on the kind of work a step is made of: GFLOPS of a
    [256, 128] x [128, 512] fp32 product (one MLP layer of the backbone on four images' tokens)
    on the current torch threads, the median of ``repeats`` timings. On this shared machine the
    same step has taken twice as long on one day as on another; the figure records what the
    machine did for a cache-resident product at the time. It does not correct the milliseconds:
    on a slow day it read 33 GFLOPS idle and 25 under load while the step took 104 and 107 ms
    (docs/performance.md)."""
    import statistics

    import torch

    a, w = torch.randn(256, 128), torch.randn(512, 128)
    for _ in range(50):
        torch.nn.functional.linear(a, w)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            torch.nn.functional.linear(a, w)
        rates.append(2 * 256 * 128 * 512 * calls / (time.perf_counter() - t) / 1e9)
    return statistics.median(rates)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", action="append", help=f"policy folder or run (repeatable; default {SHIPPED})")
    p.add_argument("--bench", default="manifests/benchmarks/sim-v1-near.json")
    p.add_argument("--episodes", default="0,1,2", help="comma-separated episode indices of the set")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads")
    a = p.parse_args(argv)

    import cv2
    import torch

    from cnsdata.sim.render import Renderer
    from cnstrain.evaluate.bench import load_benchmark

    torch.set_num_threads(a.threads)
    cv2.setNumThreads(a.threads)
    bench = load_benchmark(a.bench)
    cam = bench.recipe.camera
    renderer = Renderer(cam.width, cam.height, engine=bench.recipe.renderer)
    episodes = [int(e) for e in a.episodes.split(",")]
    from machine import describe

    print(f"# act() in the closed loop: {a.bench}, episodes {a.episodes}, {a.threads} thread(s), {describe()}\n")
    before = reference_gflops()
    print(f"reference product before the runs: {before:.1f} GFLOPS\n")
    print("| policy | steps | act ms | FPS | act CPU ms | steal | matching ms | refiner ms | polish ms | controller ms "
          "| rest ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for path in a.policy or [SHIPPED]:
        r = time_policy(path, bench, episodes, renderer)
        m = r["ms"]
        steal = "-" if r["steal"] is None else f"{100 * r['steal']:.0f} %"
        print(f"| `{path}` | {r['steps']} | {m['act']:.1f} | {r['fps']:.1f} | {r['cpu_ms']:.1f} | {steal} | "
              f"{m.get('matching', 0):.1f} | "
              f"{m.get('refiner', 0):.1f} | {m.get('polish', 0):.1f} | {m.get('controller', 0):.1f} | {m['rest']:.1f} |",
              flush=True)
    print(f"\nreference product after the runs: {reference_gflops():.1f} GFLOPS (before: {before:.1f})")


if __name__ == "__main__":
    main()
