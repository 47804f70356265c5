"""What a smaller network would buy the shipped policy's step, before anyone trains one.

The 20 FPS line of ``act()`` (docs/performance.md) is met on fast hosts of this shared machine
and missed by half on slow ones; a smaller network is the obvious lever. This benchmark times
``act()`` with the shipped weights as they are and with its matching transformer and/or backbone
cut to their first layers (the cut networks are untrained: their figures are time, not
quality), and with the ground-plane polish off, on the same observations: those of the shipped
policy's own closed loop (the first ``--steps`` steps of each given episode, recorded once), so
every variant sees the images the real loop sees. Its confidence gate is off in the replay (an
untrained cut would trip it and stop computing). Each variant's thread CPU time a step, in
interleaved rounds, the least of them kept; the ratio to the uncut policy is the figure to read.

    .venv/bin/python benchmarks/bench_smaller_network.py                      # near 0 and cns 0, 150 steps each
    .venv/bin/python benchmarks/bench_smaller_network.py --episodes default:8 --steps 300 --rounds 5
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

SHIPPED = "policies/cpu-P-wide1-plane"


def cut_network(model, matcher_layers: int | None = None, backbone_blocks: int | None = None, **settings):
    """A copy of ``model`` whose matching transformer keeps its first ``matcher_layers`` layers
    and whose backbone keeps its first ``backbone_blocks`` blocks (None: all), with the model
    settings ``settings`` (e.g. refine_plane=False); its config says so."""
    m = copy.deepcopy(model)
    changes = dict(settings)
    if matcher_layers is not None:
        m.matcher.kinds = m.matcher.kinds[:matcher_layers]
        m.matcher.layers = m.matcher.layers[:matcher_layers]
        changes["matching_layers"] = tuple(m.matcher.kinds)
    if backbone_blocks is not None:
        m.backbone.blocks = m.backbone.blocks[:backbone_blocks]
        changes["depth"] = backbone_blocks
    m.config = dataclasses.replace(m.config, **changes)
    return m


def record(path: str, episodes: list[tuple[str, int]], steps: int):
    """The policy of ``path`` as ``cnstrain eval`` builds it, and the observations of the first
    ``steps`` steps of each (set, episode) of its own closed loop."""
    from cnsdata.sim.render import Renderer
    from cnstrain.evaluate.bench import load_benchmark
    from cnstrain.evaluate.loop import run_episode
    from cnstrain.evaluate.policies import build_policy, card_spec

    runs = []
    policy = None
    for name, e in episodes:
        bench = load_benchmark(f"manifests/benchmarks/sim-v1-{name}.json")
        cam = bench.recipe.camera
        renderer = Renderer(cam.width, cam.height, engine=bench.recipe.renderer)
        policy = build_policy(card_spec(path, dt=bench.recipe.loop.dt))
        inner = getattr(policy, "policy", policy)
        seen, act = [], inner.act
        inner.act = lambda obs, act=act, seen=seen: (seen.append(obs), act(obs))[1]
        run_episode(policy, bench.episodes[e], renderer, bench.recipe.loop)
        inner.act = act
        runs.append(seen[:steps])
    return getattr(policy, "policy", policy), runs


def replay_ms(policy, model, runs) -> float:
    """Thread CPU time of ``policy.act`` a step with ``model``, over the recorded observations."""
    policy.model = model
    n, t = 0, time.thread_time()
    for seen in runs:
        policy.reset(seen[0])
        for obs in seen:
            policy.act(obs)
            n += 1
    return (time.thread_time() - t) / n * 1000


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=SHIPPED)
    p.add_argument("--episodes", default="near:0,cns:0", help="SET:EPISODE,... of the committed manifests")
    p.add_argument("--steps", type=int, default=150, help="steps recorded per episode")
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args(argv)

    import cv2
    import torch

    from machine import describe

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    episodes = [(s.split(":")[0], int(s.split(":")[1])) for s in a.episodes.split(",")]
    policy, runs = record(a.policy, episodes, a.steps)
    policy.unsure_confidence = 0.0
    base = policy.model
    n_match, n_back = len(base.matcher.layers), len(base.backbone.blocks)
    half_m, half_b = max(1, n_match // 2), max(1, n_back // 2)
    variants = {
        "as shipped": base,
        f"matcher {half_m} of {n_match} layers": cut_network(base, half_m),
        f"backbone {half_b} of {n_back} blocks": cut_network(base, None, half_b),
        f"matcher {half_m}, backbone {half_b}": cut_network(base, half_m, half_b),
        "plane polish off (Lucas-Kanade only)": cut_network(base, refine_plane=False),
        f"matcher {half_m}, backbone {half_b}, plane polish off": cut_network(base, half_m, half_b, refine_plane=False),
    }
    print(f"# act() replayed on {sum(map(len, runs))} observations of {a.policy}'s closed loop ({a.episodes}), "
          f"1 thread, {describe()}\n")
    best = {k: float("inf") for k in variants}
    for _ in range(a.rounds):
        for k, m in variants.items():
            best[k] = min(best[k], replay_ms(policy, m, runs))
    print("| network | act CPU ms a step | vs as shipped |\n|---|---|---|")
    for k, v in best.items():
        print(f"| {k} | {v:.1f} | {v / best['as shipped']:.2f} |")


if __name__ == "__main__":
    main()
