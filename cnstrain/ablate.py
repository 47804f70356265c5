"""``cnstrain ablate RECIPE --out DIR``: the paper's S / P / M ablation, over several seeds.

An ablation recipe names training recipes (the variants) and seeds. Each (variant, seed) run
is an ordinary ``cnstrain fit`` run in ``DIR/runs/VARIANT-seedN`` with ``train.seed`` set, so
the ablation resumes as its runs do. When all have finished, ``ablation.json`` and
``ablation.md`` hold training and validation loss at fixed steps (mean and spread over seeds)
and ``ablation.png`` plots training loss, validation loss and the validation direction term
against step per variant with the seed spread (the analogue of the paper's Fig. 4).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from cnsdata.config import add_set_argument, apply_overrides, from_dict, read_toml
from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_text, save_figure

from .recipe import load_train_recipe
from .train import fit, read_metrics


@dataclass(frozen=True)
class AblationRecipe:
    name: str = "ablation"
    variants: tuple[str, ...] = ()
    """Training recipes, relative to this file."""
    seeds: tuple[int, ...] = (0, 1, 2)
    report_steps: tuple[int, ...] = ()
    """Steps at which the table reports losses (default: five evenly spaced)."""
    overrides: tuple[str, ...] = ()
    """``key.path=value`` overrides applied to every run (e.g. "train.steps=200")."""
    smooth: int = 5
    """Moving-average window (logged points) for the table's training loss and the plot."""

    def __post_init__(self):
        if len(self.variants) < 2:
            raise ValueError("variants: an ablation needs at least two training recipes")
        if not self.seeds:
            raise ValueError("seeds: at least one seed")
        if self.smooth < 1:
            raise ValueError("smooth must be at least 1")


def load_ablation(path: str | Path, sets: Sequence[str] = ()) -> AblationRecipe:
    """Read an ablation recipe; ``sets``: ``key.path=value`` overrides of its own keys (as
    ``--set`` gives them; ``overrides`` is the list applied to every run)."""
    return from_dict(AblationRecipe, apply_overrides(read_toml(path), sets), path)


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    head = c[1:k] / np.arange(1, k)
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def _value_at(steps: np.ndarray, values: np.ndarray, step: int) -> float:
    """The logged value at the last logged step <= ``step``."""
    i = np.searchsorted(steps, step, side="right") - 1
    return float(values[i]) if i >= 0 else float("nan")


def summarise(runs: dict[str, dict[int, Path]], report_steps: list[int], smooth: int) -> dict:
    table = {}
    curves = {}
    for variant, by_seed in runs.items():
        rows = {"train_loss": {}, "val_loss": {}, "val_loss_norm": {}, "val_loss_dir": {}}
        curves[variant] = {}
        for seed, run_dir in by_seed.items():
            m = read_metrics(run_dir)
            tr = [r for r in m if "loss" in r]
            va = [r for r in m if "val_loss" in r]
            ts, tl = np.array([r["step"] for r in tr]), _smooth(np.array([r["loss"] for r in tr]), smooth)
            vs, vl = np.array([r["step"] for r in va]), np.array([r["val_loss"] for r in va])
            vd = np.array([r.get("val_loss_dir", np.nan) for r in va])
            curves[variant][seed] = (ts, tl, vs, vl, vd)
            for s in report_steps:
                rows["train_loss"].setdefault(s, []).append(_value_at(ts, tl, s))
                if len(vs):
                    rows["val_loss"].setdefault(s, []).append(_value_at(vs, vl, s))
                    for part in ("val_loss_norm", "val_loss_dir"):
                        ys = np.array([r.get(part, np.nan) for r in va])
                        rows[part].setdefault(s, []).append(_value_at(vs, ys, s))
        table[variant] = {
            kind: {str(s): {"mean": float(np.nanmean(v)), "std": float(np.nanstd(v)), "n": len(v)} for s, v in per.items()}
            for kind, per in rows.items()
        }
    return {"table": table, "curves": curves}


def write_outputs(out: Path, recipe: AblationRecipe, runs, report_steps, summary) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    data = {
        "name": recipe.name,
        "seeds": list(recipe.seeds),
        "report_steps": report_steps,
        "runs": {v: {str(s): str(p) for s, p in d.items()} for v, d in runs.items()},
        "table": summary["table"],
    }
    atomic_write_text(out / "ablation.json", json.dumps(data, indent=1) + "\n")
    lines = [f"# Ablation {recipe.name}", "", f"Seeds: {', '.join(map(str, recipe.seeds))}. Mean ± std over seeds; "
             f"training loss smoothed over {recipe.smooth} logged points.", ""]
    titles = {"train_loss": "training loss", "val_loss": "validation loss",
              "val_loss_norm": "validation loss, norm term (L1 on the log-norm)",
              "val_loss_dir": "validation loss, direction term (1 - cos)"}
    for kind, title in titles.items():
        lines += [f"## {title}", "", "| variant | " + " | ".join(f"step {s}" for s in report_steps) + " |",
                  "|---|" + "---|" * len(report_steps)]
        for variant, t in summary["table"].items():
            cells = [f"{t[kind][str(s)]['mean']:.4f} ± {t[kind][str(s)]['std']:.4f}" if str(s) in t[kind] else "–" for s in report_steps]
            lines.append(f"| {variant} | " + " | ".join(cells) + " |")
        lines.append("")
    atomic_write_text(out / "ablation.md", "\n".join(lines))
    fig, axes = plt.subplots(1, 3, figsize=(18, 4))
    for (variant, by_seed), color in zip(summary["curves"].items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        for ax, idx in ((axes[0], (0, 1)), (axes[1], (2, 3)), (axes[2], (2, 4))):
            series = [(c[idx[0]], c[idx[1]]) for c in by_seed.values() if len(c[idx[0]])]
            if not series:
                continue
            n = min(len(s[0]) for s in series)
            steps = series[0][0][:n]
            ys = np.stack([s[1][:n] for s in series])
            ax.plot(steps, ys.mean(0), color=color, label=variant)
            ax.fill_between(steps, ys.min(0), ys.max(0), color=color, alpha=0.2)
    for ax, title in zip(axes, ("training loss", "validation loss", "validation direction term (1 - cos)")):
        ax.set_xlabel("step")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{recipe.name}: mean over {len(recipe.seeds)} seeds, band = min..max")
    fig.tight_layout()
    try:
        save_figure(fig, out / "ablation.png", dpi=100)
    finally:
        plt.close(fig)
    return [out / "ablation.json", out / "ablation.md", out / "ablation.png"]


def ablate(recipe_path: str | Path, out: str | Path, progress: bool = True, sets: Sequence[str] = ()) -> dict:
    recipe_path = Path(recipe_path)
    recipe = load_ablation(recipe_path, sets)
    out = Path(out)
    runs: dict[str, dict[int, Path]] = {}
    total_steps = 0
    paths = []
    for variant_path in recipe.variants:
        path = (recipe_path.parent / variant_path).resolve()
        if not path.is_file():
            raise UserError(f"variants: no such training recipe {variant_path!r}", recipe_path)
        paths.append(path)
    # Seeds outer, variants inner: an interrupted ablation already compares every variant.
    for seed in recipe.seeds:
        for path in paths:
            train = load_train_recipe(path, list(recipe.overrides) + [f"train.seed={seed}"])
            total_steps = train.train.steps
            run_dir = out / "runs" / f"{train.name}-seed{seed}"
            runs.setdefault(train.name, {})[seed] = run_dir
            fit(train, run_dir, progress=progress)
    report = list(recipe.report_steps) or sorted({max(1, round(total_steps * f)) for f in (0.1, 0.25, 0.5, 0.75, 1.0)})
    summary = summarise(runs, report, recipe.smooth)
    for p in write_outputs(out, recipe, runs, report, summary):
        print(f"wrote {p}")
    return summary["table"]


def configure_parser(p) -> None:
    p.add_argument("recipe", help="ablation recipe (TOML), e.g. recipes/ablations/S-P-M.toml")
    p.add_argument("--out", required=True, help="output directory (runs/ inside; resumable)")
    add_set_argument(p)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    ablate(args.recipe, args.out, progress=not args.no_progress, sets=args.set)
    return 0
