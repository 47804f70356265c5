"""``cnstrain eval``: the closed-loop servo benchmark (SR, TE, RE, steps, FPS) in pybullet.

::

    cnstrain eval --policy POLICY --bench BENCH --out DIR      # evaluate, write DIR/results.*
    cnstrain eval --build recipes/bench/*.toml --out manifests/benchmarks   # (re)build manifests
    cnstrain eval --table DIR [DIR ...]                         # one paper-format table
    cnstrain eval --table results/*/* --by-set                  # a row a policy, a column a set
    cnstrain eval --table results/*/* --by-scene                # a row a policy, by ground texture and objects

POLICY is a baseline name (pbvs-oracle, canonical-oracle, sift-pbvs, orb-pbvs, sift-ibvs,
orb-ibvs), a training run directory, a checkpoint folder or a model.safetensors file. BENCH is
a bench recipe (recipes/bench/*.toml) or a built manifest (manifests/benchmarks/*.json).
See docs/benchmark.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from cnsdata.config import add_set_argument
from cnsdata.errors import UserError

from .bench import (DEFAULT_MANIFEST_DIR, Benchmark, BenchRecipe, Episode, LoopConfig, build_benchmark,
                    load_bench_recipe, load_benchmark, read_manifest, write_manifest)
from .loop import EpisodeResult, run_episode
from .policies import NAMES, PolicySpec, build_policy, card_spec, make_spec

__all__ = ["Benchmark", "BenchRecipe", "Episode", "EpisodeResult", "LoopConfig", "PolicySpec", "build_benchmark",
           "build_policy", "configure_parser", "evaluate_policy", "load_benchmark", "make_spec", "read_manifest",
           "run", "run_episode", "write_manifest"]


def configure_parser(p) -> None:
    p.add_argument("policy_pos", nargs="?", metavar="POLICY", help="same as --policy")
    p.add_argument("--policy", help=f"baseline name ({', '.join(NAMES)}), run dir, checkpoint or model.safetensors")
    p.add_argument("--bench", help="bench recipe (.toml) or benchmark manifest (.json)")
    p.add_argument("--out", help="output directory (results.json, results.md, plots); with --build: manifest folder")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default 2)")
    p.add_argument("--episodes", type=int, default=None, metavar="N", help="only the first N episodes")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="override the set's step limit (600); recorded in results.json (for quick demos)")
    p.add_argument("--no-hybrid", action="store_true", help="neural policy: PBVS only (Table I row 7)")
    p.add_argument("--focal-unaware", action="store_true",
                   help="neural policy / canonical-oracle: no denormalisation (d* = 1, no focal correction)")
    p.add_argument("--arrive", type=float, default=None, metavar="SPEED",
                   help="neural policy: command zero once the predicted normalised speed is below SPEED "
                        "(the network judges itself arrived; 0: off; default: the exported policy's own, "
                        "from its card.json, else off)")
    p.add_argument("--unsure-confidence", type=float, default=None, metavar="C",
                   help="neural policy: hold still once the mean match confidence has stayed below C for "
                        "--unsure-steps steps (the episode ends lost; 0: off; default: the exported policy's own, "
                        "from its card.json, else off)")
    p.add_argument("--unsure-steps", type=int, default=None, metavar="N",
                   help="steps in a row for --unsure-confidence (default: the card's, else 10)")
    p.add_argument("--unsure-after", type=int, default=None, metavar="N",
                   help="--unsure-confidence counts steps from step N of an episode on (default: the card's, else 0)")
    p.add_argument("--adaptive-gain", type=float, nargs="+", default=None, metavar="X",
                   help="neural policy, AT_ZERO KNEE [CONFIDENCE]: multiply the command by 1 + (AT_ZERO - 1) "
                        "exp(-speed / KNEE) of the predicted normalised speed on the steps whose mean match confidence "
                        "is at least CONFIDENCE (default 0; AT_ZERO 1: none; default: the exported policy's own, from "
                        "its card.json, else none)")
    p.add_argument("--kalman", action=argparse.BooleanOptionalAction, default=None,
                   help="smooth the commanded velocity with a Kalman filter (--no-kalman: do not; default: as the "
                        "exported policy's card.json says, else off)")
    p.add_argument("--kalman-q", type=float, default=None,
                   help="Kalman process noise (unit-world (1/s^2)^2; default: the card's, else 1)")
    p.add_argument("--kalman-r", type=float, default=None,
                   help="Kalman measurement noise (unit-world (1/s)^2; default: the card's, else 1e-3)")
    p.add_argument("--device", default="cpu", help="torch device of the neural policy")
    p.add_argument("--label", default=None, help="row label in the tables (default from the policy and options)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--build", nargs="+", metavar="RECIPE", help="build benchmark manifests from bench recipes")
    add_set_argument(p)  # bench recipe values (--bench RECIPE.toml, --build)
    p.add_argument("--table", nargs="+", metavar="DIR", help="print one table of several eval output directories")
    p.add_argument("--by-set", action="store_true",
                   help="with --table: one row a policy, one column a benchmark set (every committed manifest)")
    p.add_argument("--by-scene", action="store_true",
                   help="with --table: one row a policy, its episodes pooled over the folders given: successes "
                        "by ground texture and by the number of objects in the scene")


def evaluate_policy(policy: str, bench: str | Path | Benchmark, out: str | Path | None = None, workers: int = 2,
                    episodes: int | None = None, plots: bool = True, progress: bool = False, label: str | None = None,
                    max_steps: int | None = None, **options) -> dict:
    """Evaluate ``policy`` (name or path) on ``bench``; writes ``out`` when given; returns
    the results dict (what results.json holds)."""
    from .report import build_results, write_outputs
    from .runner import evaluate

    b = bench if isinstance(bench, Benchmark) else load_benchmark(bench, progress=progress)
    opts = {k: v for k, v in options.items() if v is not None}
    opts.setdefault("dt", b.recipe.loop.dt)
    spec = card_spec(policy, **opts)
    if spec.neural:  # the cores shared among the workers
        spec = dataclasses.replace(spec, torch_threads=max(1, (os.cpu_count() or 1) // max(1, workers)))
    n = len(b.episodes) if episodes is None else max(0, min(episodes, len(b.episodes)))
    if n == 0:
        raise UserError("no episode to run (--episodes must be at least 1)")
    loop = b.recipe.loop
    if max_steps is not None:
        loop = dataclasses.replace(loop, max_steps=max_steps)
    if out is None:
        results = evaluate(spec, b, workers, loop=loop, episodes=list(range(n)), progress=progress)
    else:  # each episode kept as it ends; those an earlier run of the same key kept are read back
        from .resume import KeptEpisodes

        episodes_kept = KeptEpisodes(out, spec, b, loop)
        kept = episodes_kept.load(n)
        if kept:
            print(f"cnstrain eval: {len(kept)} of {n} episodes kept in {out} from an earlier run; running the other {n - len(kept)}")
        todo = [i for i in range(n) if i not in kept]
        done = evaluate(spec, b, workers, loop=loop, episodes=todo, progress=progress,
                        on_result=episodes_kept.save) if todo else []
        results = sorted([*kept.values(), *done], key=lambda r: r.index)
    options_out = {"hybrid": spec.hybrid, "focal_aware": spec.focal_aware, "kalman": spec.kalman}
    if spec.neural and spec.arrive:
        options_out["arrive"] = spec.arrive
    if spec.neural and spec.unsure_confidence:
        options_out.update(unsure_confidence=spec.unsure_confidence, unsure_steps=spec.unsure_steps,
                           unsure_after=spec.unsure_after)
    if spec.neural and spec.adaptive_gain is not None and spec.adaptive_gain[0] != 1.0:
        options_out["adaptive_gain"] = list(spec.adaptive_gain)
    if spec.kalman:
        options_out.update(kalman_q=spec.kalman_q, kalman_r=spec.kalman_r)
    res = build_results(label or spec.label(), spec.policy, b, results, options_out, loop)
    if out is not None:
        write_outputs(out, res, results, b, plots=plots)
        episodes_kept.prune()
    return res


def run(args) -> int:
    from .report import combined_table, pm, scene_table, sets_table, sr_text

    if args.by_set and args.by_scene:
        raise UserError("--by-set and --by-scene are two tables: give one")
    if (args.by_set or args.by_scene) and not args.table:
        raise UserError("--by-set and --by-scene go with --table DIR [DIR ...]")
    if args.table:
        sets = sorted(p.stem for p in DEFAULT_MANIFEST_DIR.glob("*.json"))
        print(sets_table(args.table, sets) if args.by_set else scene_table(args.table) if args.by_scene
              else combined_table(args.table), end="")
        return 0
    if args.build:
        if not args.out:
            raise UserError("--build needs --out (the manifest folder, e.g. manifests/benchmarks)")
        for path in args.build:
            recipe = load_bench_recipe(path, args.set)
            dest = write_manifest(build_benchmark(recipe, progress=not args.no_progress), Path(args.out) / f"{recipe.name}.json")
            print(f"cnstrain eval: wrote {dest} ({recipe.episodes} episodes, recipe {recipe.hash[:12]})")
        return 0
    policy = args.policy or args.policy_pos
    if args.policy and args.policy_pos and args.policy != args.policy_pos:
        raise UserError("give the policy once (positional or --policy)")
    if not policy:
        raise UserError("--policy is required (a baseline name, run directory, checkpoint or model.safetensors)")
    if not args.bench:
        raise UserError("--bench is required (a bench recipe .toml or manifest .json)")
    if not args.out:
        raise UserError("--out is required (the output directory)")
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    if args.episodes is not None and args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if args.arrive is not None and not 0.0 <= args.arrive < 10.0:
        raise UserError(f"--arrive must be in [0, 10), got {args.arrive}")
    if args.unsure_confidence is not None and not 0.0 <= args.unsure_confidence < 1.0:
        raise UserError(f"--unsure-confidence must be in [0, 1), got {args.unsure_confidence}")
    if args.unsure_steps is not None and args.unsure_steps < 1:
        raise UserError(f"--unsure-steps must be at least 1, got {args.unsure_steps}")
    if args.unsure_after is not None and args.unsure_after < 0:
        raise UserError(f"--unsure-after must be at least 0, got {args.unsure_after}")
    if args.adaptive_gain is not None:
        from cnstrain.policy import adaptive_gain_values

        try:
            adaptive_gain_values(args.adaptive_gain)
        except ValueError as e:
            raise UserError(f"--adaptive-gain: {e}") from None
    for name in ("kalman_q", "kalman_r"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.max_steps is not None and args.max_steps < 1:
        raise UserError("--max-steps must be at least 1")
    bench = load_benchmark(args.bench, progress=not args.no_progress, sets=args.set)
    res = evaluate_policy(policy, bench, args.out, args.workers, args.episodes, plots=not args.no_plots,
                          progress=not args.no_progress, label=args.label, max_steps=args.max_steps, hybrid=not args.no_hybrid,
                          focal_aware=not args.focal_unaware, kalman=args.kalman, kalman_q=args.kalman_q,
                          kalman_r=args.kalman_r, device=args.device, arrive=args.arrive,
                          unsure_confidence=args.unsure_confidence, unsure_steps=args.unsure_steps,
                          unsure_after=args.unsure_after,
                          adaptive_gain=None if args.adaptive_gain is None else tuple(args.adaptive_gain))
    s = res["summary"]
    print(f"cnstrain eval: {res['label']} on {res['bench']['name']}: SR {sr_text(s)}, "
          f"TE {pm(s['te_mm']['success'])} mm, RE {pm(s['re_deg']['success'])} deg (successes); "
          f"wrote {Path(args.out) / 'results.json'}")
    return 0
