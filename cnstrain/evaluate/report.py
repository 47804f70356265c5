"""What ``cnstrain eval`` writes: results.json, results.md, trajectories.npz and PNG plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_text, save_figure, save_npz

from .loop import SPEED_RATIO_COSINE, EpisodeResult
from .metrics import OBJECT_BIN_LABELS, ground_order, scene_traits, success_by_initial_re, success_by_scene, summarise

RESULTS_VERSION = 1


def pm(stat: dict, digits: int = 3) -> str:
    """'mean±std' of a mean_std dict, or '-' when empty."""
    if not stat or stat.get("n", 0) == 0:
        return "-"
    return f"{stat['mean']:.{digits}f}±{stat['std']:.{digits}f}"


def sr_text(s: dict) -> str:
    lo, hi = s["success_rate_ci95"]
    return f"{s['successes']}/{s['episodes']} [{100 * lo:.0f}-{100 * hi:.0f} %]"


def build_results(label: str, policy: str, bench, results: list[EpisodeResult], options: dict, loop=None) -> dict:
    loop = loop or bench.recipe.loop
    dt = loop.dt
    traits = {e.index: scene_traits(e.spec) for e in bench.episodes}
    records = [dict(r.record(), dt=dt, **traits[r.index]) for r in results]
    return {"version": RESULTS_VERSION, "label": label, "policy": policy, "options": options,
            "bench": {"name": bench.name, "description": bench.recipe.description, "source": bench.source,
                      "recipe_hash": bench.recipe.hash, **({"sets": list(bench.sets)} if bench.sets else {})},
            "loop": {k: getattr(loop, k) for k in loop.__dataclass_fields__},
            "summary": summarise(records), "episodes": records}


TABLE_HEADER = ("| Configuration | SR | TE (mm) | RE (deg) | TE all (mm) | RE all (deg) | steps | below ground | FPS |\n"
                "|---|---|---|---|---|---|---|---|---|\n")


def table_row(res: dict, label: str | None = None) -> str:
    s = res["summary"]
    fps = "-" if s["fps"] is None else f"{s['fps']:.0f}"
    return (f"| {label or res['label']} | {sr_text(s)} | {pm(s['te_mm']['success'])} | {pm(s['re_deg']['success'])} "
            f"| {pm(s['te_mm']['all'], 1)} | {pm(s['re_deg']['all'], 2)} | {pm(s['steps']['success'], 0)} "
            f"| {s['stop_reasons'].get('below_ground', 0)} | {fps} |\n")


def results_markdown(res: dict) -> str:
    s = res["summary"]
    lines = [f"# {res['label']} on {res['bench']['name']}\n\n",
             f"{res['bench']['description']}\n\n" if res["bench"]["description"] else "",
             "SR with its Wilson 95 % interval; TE and RE as mean±std over the successful episodes "
             "(the paper's format), then over all episodes; steps to stop of the successful episodes; "
             "FPS of policy.act alone.\n\n",
             TABLE_HEADER, table_row(res),
             f"\nStop reasons: {', '.join(f'{k} {v}' for k, v in s['stop_reasons'].items())}; "
             f"steps without an estimate: {s['failed_steps']} of {s['policy_calls']}; "
             f"steps with the scene centre out of view: {s.get('out_of_view_steps', 0)}.\n\n",
             "Successes by initial rotation error: "
             + ", ".join(f"{b['lo']:.0f}-{b['hi']:.0f} deg {b['successes']}/{b['episodes']}"
                         for b in success_by_initial_re(res["episodes"])) + ".\n\n",
             scene_line(success_by_scene(res["episodes"])),
             speed_line(s.get("speed_ratio")),
             "| episode | success | stop | steps | TE (mm) | RE (deg) | initial TE (mm) | initial RE (deg) | d* (m) |\n",
             "|---|---|---|---|---|---|---|---|---|\n"]
    for r in res["episodes"]:
        lines.append(f"| {r['index']} | {'yes' if r['success'] else 'no'} | {r['stop_reason']} | {r['steps']} "
                     f"| {r['te_mm']:.3f} | {r['re_deg']:.3f} | {r['initial_te_mm']:.0f} | {r['initial_re_deg']:.1f} "
                     f"| {r['d_star']:.3f} |\n")
    lines.append("\n![camera paths](trajectories-3d.png)\n\n![errors](errors.png)\n")
    return "".join(lines)


def speed_line(ratio: dict | None) -> str:
    """results.md's line of the policy's speed against the expert's where their directions
    agree ('' without it)."""
    if ratio is None:
        return ""
    return (f"Speed against the expert's (PBVS of the true pose) on the steps heading its way (cosine >= "
            f"{SPEED_RATIO_COSINE}): median {ratio['median']:.2f} over {ratio['episodes']} episodes "
            f"(1: as fast; below 1 the policy closes more slowly).\n\n")


def scene_line(scenes: dict | None) -> str:
    """results.md's line of successes by ground texture and by number of objects ('' without
    the scene traits)."""
    if scenes is None:
        return ""

    def part(rows):
        return ", ".join(f"{r['name']} {r['successes']}/{r['episodes']}" for r in rows if r["episodes"])

    return f"Successes by ground texture: {part(scenes['ground'])}; by objects in the scene: {part(scenes['objects'])}.\n\n"


def plot_trajectories(results: list[EpisodeResult], bench, path: Path, max_paths: int = 6) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = {e.index: e for e in bench.episodes}
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for k, r in enumerate(results[:max_paths]):
        e = eps[r.index]
        c = f"C{k % 10}"
        p = r.positions
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=c, lw=1.2, label=f"ep {r.index} ({'ok' if r.success else r.stop_reason})")
        ax.scatter(*p[0], color=c, marker="o", s=18)
        d = e.T_world_des[:3, 3]
        ax.scatter(*d, color=c, marker="*", s=80)
        ax.quiver(*d, *(e.T_world_des[:3, 2] * 0.1 * e.d_star), color=c, lw=0.8)
        ax.scatter(*e.spec.center, color="k", marker="x", s=30)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("camera paths (o start, * desired, x scene centre)")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def plot_errors(results: list[EpisodeResult], dt: float, path: Path, max_curves: int = 20) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, r in enumerate(results[:max_curves]):
        t = np.arange(len(r.errors)) * dt
        style = "-" if r.success else "--"
        axes[0].semilogy(t, np.maximum(r.errors[:, 0], 1e-4), style, lw=1, color=f"C{k % 10}")
        axes[1].semilogy(t, np.maximum(r.errors[:, 1], 1e-5), style, lw=1, color=f"C{k % 10}")
    axes[0].set_ylabel("translation error (mm)")
    axes[1].set_ylabel("rotation error (deg)")
    _finish(fig, axes, "time (s)", "errors against time (dashed: failed episodes)", path)


def _finish(fig, axes, xlabel: str, title: str, path: Path) -> None:
    """Label, grid, title and save a row of plots, then close the figure."""
    import matplotlib.pyplot as plt

    for a in axes:
        a.set_xlabel(xlabel)
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def plot_diagnostics(results: list[EpisodeResult], path: Path, max_episodes: int = 6) -> None:
    """Per step of the first episodes: cosine between the policy's and the expert's velocity
    along the policy's own trajectory, and both speeds (unit world), so a failure shows where
    it happens."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .loop import step_diagnostics

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for k, r in enumerate(results[:max_episodes]):
        if r.expert is None or not len(r.expert):
            continue
        d = step_diagnostics(r)
        steps = np.arange(len(d["cosine"]))
        c = f"C{k % 10}"
        style = "-" if r.success else "--"
        axes[0].plot(steps, d["cosine"], style, lw=1, color=c, label=f"ep {r.index}")
        axes[1].semilogy(steps, np.maximum(d["speed"], 1e-6), style, lw=1, color=c)
        axes[1].semilogy(steps, np.maximum(d["expert_speed"], 1e-6), ":", lw=1, color=c)
    axes[0].set_ylabel("cos(policy, expert)")
    axes[0].set_ylim(-1.05, 1.05)
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].set_ylabel("unit-world speed (solid: policy, dotted: expert)")
    _finish(fig, axes, "step", "along the policy's own trajectory (dashed: failed episodes)", path)


def write_outputs(out_dir: str | Path, res: dict, results: list[EpisodeResult], bench, plots: bool = True) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.json", json.dumps(res, indent=1) + "\n")
    atomic_write_text(out / "results.md", results_markdown(res))
    keys = ("positions", "errors", "velocities", "expert", "confidence")
    save_npz(out / "trajectories.npz", **{f"ep{r.index:04d}_{k}": getattr(r, k) for r in results for k in keys})
    if plots:
        plot_trajectories(results, bench, out / "trajectories-3d.png")
        plot_errors(results, bench.recipe.loop.dt, out / "errors.png")
        plot_diagnostics(results, out / "diagnostics.png")
    return out


def read_results(d: str | Path) -> dict:
    """An eval output directory's results.json; a missing or malformed one is a UserError."""
    p = Path(d) / "results.json"
    if not p.is_file():
        raise UserError("no results.json here (not a cnstrain eval output directory)", d)
    try:
        res = json.loads(p.read_text())
        res["summary"]["successes"], res["bench"]["name"], res["label"]
        return res
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise UserError(f"malformed results.json ({type(exc).__name__})", p) from None


def summary_entry(res: dict) -> dict:
    """A results.json in brief (a policy card's closed-loop row): set, label, successes of
    episodes, TE and RE over the successes, and the episodes that ended below the ground
    (where the results count them)."""
    s = res["summary"]
    entry = {"bench": res["bench"]["name"], "label": res["label"], "successes": s["successes"], "episodes": s["episodes"],
             "te_mm_success": s["te_mm"]["success"], "re_deg_success": s["re_deg"]["success"]}
    if "below_ground" in s:
        entry["below_ground"] = int(s["below_ground"])
    return entry


def _num(x: float) -> str:
    return f"{x:.2f}" if abs(x) < 10 else f"{x:.1f}"


def result_cell(entry: dict | None, units: bool = True) -> str:
    """'20/20, 5.90 mm, 0.44 deg' (TE and RE over the successful episodes; without ``units``
    '20/20, 5.90, 0.44'), the SR alone when none succeeded, or 'not run'."""
    if entry is None:
        return "not run"
    te, re = entry.get("te_mm_success") or {}, entry.get("re_deg_success") or {}
    sr = f"{entry['successes']}/{entry['episodes']}"
    if not te.get("n"):
        return sr
    mm, deg = (" mm", " deg") if units else ("", "")
    return f"{sr}, {_num(te['mean'])}{mm}, {_num(re['mean'])}{deg}"


def combined_table(dirs: list[str]) -> str:
    """The paper-format table of several eval output directories (one row each)."""
    rows = [TABLE_HEADER.replace("| Configuration |", "| Configuration | Set |").replace("|---|", "|---|---|", 1)]
    for d in dirs:
        res = read_results(d)
        rows.append(table_row(res).replace(f"| {res['label']} |", f"| {res['label']} | {res['bench']['name']} |", 1))
    return "".join(rows)


def sets_table(dirs: list[str], sets: list[str]) -> str:
    """One row a policy (label), one column a benchmark set: 'SR, TE (mm), RE (deg)' of each
    eval output directory, 'not run' where a policy has none for a set."""
    entries = [summary_entry(read_results(d)) for d in dirs]
    labels = list(dict.fromkeys(e["label"] for e in entries))
    extra = [b for b in dict.fromkeys(e["bench"] for e in entries) if b not in sets]
    cols = list(sets) + extra
    rows = ["| policy | " + " | ".join(f"`{c.removeprefix('sim-v1-')}`" for c in cols) + " |\n",
            "|---|" + "---|" * len(cols) + "\n"]
    for lab in labels:
        cells = [result_cell(next((e for e in entries if e["label"] == lab and e["bench"] == c), None), units=False)
                 for c in cols]
        rows.append(f"| {lab} | " + " | ".join(cells) + " |\n")
    return "".join(rows)


def scene_records(res: dict, d: str | Path) -> list[dict]:
    """The episodes of a results.json with their scene traits (:func:`scene_traits`): as
    recorded, or, for results written before the traits were, from the benchmark the results
    name (a manifest: the path they give, else the committed manifest of that name; a bench
    recipe: built again with the ``--set`` overrides they record), when its recipe hash is
    theirs."""
    from .bench import DEFAULT_MANIFEST_DIR, load_benchmark, read_manifest

    episodes = res["episodes"]
    if all("ground" in r and "objects" in r for r in episodes):
        return episodes
    src = Path(res["bench"].get("source", ""))
    cands = []
    if src.suffix == ".json":
        cands = [lambda: read_manifest(src), lambda: read_manifest(DEFAULT_MANIFEST_DIR / src.name)]
    elif src.suffix == ".toml":
        cands = [lambda: load_benchmark(src, sets=res["bench"].get("sets", ()))]
    for load in cands:
        try:
            bench = load()
        except UserError:
            continue
        traits = {e.index: scene_traits(e.spec) for e in bench.episodes}
        if bench.recipe.hash == res["bench"].get("recipe_hash") and all(r["index"] in traits for r in episodes):
            return [dict(r, **traits[r["index"]]) for r in episodes]
    raise UserError("no scene traits in results.json (written before they were recorded), and the benchmark "
                    f"it names ({src}) is not here with its recipe hash; run the eval again", Path(d) / "results.json")


def scene_table(dirs: list[str]) -> str:
    """One row a policy (label), its episodes pooled over the eval output directories given
    (several sets, or several draws under one label): successes of episodes by ground texture
    and by the number of objects in the scene (:func:`success_by_scene`), '-' where none."""
    pooled: dict[str, list[dict]] = {}
    for d in dirs:
        res = read_results(d)
        pooled.setdefault(res["label"], []).extend(scene_records(res, d))
    tables = {lab: success_by_scene(recs) for lab, recs in pooled.items()}
    kinds = ground_order(r["name"] for t in tables.values() for r in t["ground"])
    bins = OBJECT_BIN_LABELS
    rows = ["| policy | episodes | " + " | ".join(f"ground `{k}`" for k in kinds) + " | "
            + " | ".join(f"{b} object{'' if b == '1' else 's'}" for b in bins) + " |\n",
            "|---|---|" + "---|" * (len(kinds) + len(bins)) + "\n"]
    for lab, t in tables.items():
        cell = {("g", r["name"]): r for r in t["ground"]} | {("o", r["name"]): r for r in t["objects"]}
        cells = [cell.get(("g", k)) for k in kinds] + [cell.get(("o", b)) for b in bins]
        text = ["-" if not c or not c["episodes"] else f"{c['successes']}/{c['episodes']}" for c in cells]
        rows.append(f"| {lab} | {len(pooled[lab])} | " + " | ".join(text) + " |\n")
    return "".join(rows)
