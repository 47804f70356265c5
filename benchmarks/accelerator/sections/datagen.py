"""Pairs per second of the project's shard builder (paper data recipe), one worker a core."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from ..children import _flush_c_stdio, child_cmd, read_child_out
from ..util import ROOT, now, rc_text, tail

if TYPE_CHECKING:
    from ..runner import Runner, Section


def child_datagen(args: dict, result: dict, save) -> None:
    """Build shards with the project's ShardBuilder (what `cnsdata generate` runs in a worker)."""
    from cnsdata.dataset.generate import ShardBuilder
    from cnsdata.dataset.manifest import SHARD_DIR
    from cnsdata.dataset.recipe import load_data_recipe

    recipe = load_data_recipe(args["recipe"], args["overrides"])
    out = Path(args["out"])
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    t0 = now()
    builder = ShardBuilder(recipe, revision="gpu-check")
    result["builder_s"] = now() - t0
    result["shards"] = []
    t0 = now()
    for k in args["shards"]:
        _, stats = builder.build(k, out)
        result["shards"].append(dataclasses.asdict(stats))
        result["wall_s"] = now() - t0
        save()
    builder.close()
    _flush_c_stdio()


def section_datagen(run: Runner, sec: Section):
    from cnsdata.dataset.recipe import load_data_recipe

    plan, r = run.plan, sec.results
    workers = plan.datagen_workers or os.cpu_count() or 1
    per_worker, sps = plan.datagen_shards_per_worker, plan.datagen_samples_per_shard
    recipe_path = ROOT / "recipes/experiments/data/paper.toml"
    paper = load_data_recipe(recipe_path)
    paper_pairs = paper.output.num_shards * paper.output.samples_per_shard
    s = plan.datagen_size
    r.update(recipe="recipes/experiments/data/paper.toml", px=s, workers=workers, samples_per_shard=sps,
             shards_per_worker=per_worker, paper_pairs=paper_pairs,
             what="one process per core, each a ShardBuilder (scene assembly, rendering, labels, jpeg, MCAP), "
                  "as `cnsdata generate --workers N` runs them; start-up excluded from the steady rate")
    engines = ["tiny"]
    if run.egl.get("usable") or "egl" not in run.selected:
        engines.append("egl")
    else:
        sec.skip("EGL data generation", "EGL unusable (see the egl section)")
    rows = []
    for e_i, engine in enumerate(engines):
        share = sec.left() / (len(engines) - e_i)
        if share < 3:
            sec.not_measured(f"{engine} generation")
            continue
        over = {"renderer": engine, "camera": {"width": s, "height": s},
                "output": {"samples_per_shard": sps, "samples_per_scene": min(sps, paper.output.samples_per_scene),
                           "num_shards": workers * per_worker}}
        out_dir = run.tmp / f"datagen-{engine}"
        t0 = now()
        procs = []
        for w in range(workers):
            path = run.tmp / f"datagen-{engine}-{w}.json"
            a = {"recipe": str(recipe_path), "overrides": over, "out": str(out_dir), "tmp": str(run.tmp),
                 "shards": list(range(w, workers * per_worker, workers))}
            procs.append((run.children.start(child_cmd("datagen", a, path), env=run.child_env()), path))
        problems, results = [], []
        for proc, path in procs:
            _, err, timed_out = run.children.wait(proc, share - (now() - t0))
            res = read_child_out(path)
            results.append(res)
            if timed_out or proc.returncode != 0:
                problems.append(("timed out" if timed_out else rc_text(proc.returncode))
                                + (f": {res.get('error')}" if res.get("error") else f"; {tail(err, 200)!r}"))
        wall = now() - t0
        shards = [st for res in results for st in res.get("shards", [])]
        samples = sum(st["samples"] for st in shards)
        row = {"renderer": engine, "px": s, "workers": workers, "samples": samples,
               "wall_s": wall, "problems": problems[:3], "failed_workers": len(problems)}
        rates = [sum(st["samples"] for st in res["shards"]) / res["wall_s"] for res in results
                 if res.get("shards") and res.get("wall_s")]
        if samples:
            wsum = sum(st["wall_s"] for st in shards)
            row.update(pairs_per_s_steady=sum(rates), pairs_per_s_wall=samples / wall,
                       render_share=sum(st["render_s"] for st in shards) / wsum,
                       ms_per_pair_per_worker=1e3 * wsum / samples,
                       paper_dataset_hours=paper_pairs / sum(rates) / 3600)
            if engine == "egl" and run.egl.get("software"):
                row["note"] = f"software EGL ({run.egl.get('renderer')})"
        rows.append(row)
        r["rows"] = rows
        shutil.rmtree(out_dir, ignore_errors=True)
    r["rows"] = rows
    return "ok"
