"""Validation curves of a staged training chain on one time axis (docs/notebook.md's figure).

    .venv/bin/python scripts/plot_stages.py --out docs/images/servo-chain.png \
        --runs runs/cpu-P-near runs/cpu-P-near-dagger runs/cpu-P-near-teacher runs/cpu-P-near-dagger2 \
        --extra runs/cpu-P-near-truth --constant 0.648

Each run's steps continue the previous run's (the stages of an ``init_from`` chain); ``--extra``
runs start at step 0 (another arm). Left: the validation direction term (1 - cos) with the
constant-direction baseline; right: the validation match accuracy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from cnstrain.train import read_metrics

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True)
    ap.add_argument("--extra", nargs="*", default=[])
    ap.add_argument("--constant", type=float, default=None, help="constant-direction baseline's direction term")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    offset = 0
    series = [(r, True) for r in a.runs] + [(r, False) for r in a.extra]
    for k, (run, chained) in enumerate(series):
        val = [r for r in read_metrics(run) if "val_loss_dir" in r]
        start = offset if chained else 0
        steps = [start + r["step"] for r in val]
        name = Path(run).resolve().name
        axes[0].plot(steps, [r["val_loss_dir"] for r in val], "o-", ms=3, color=f"C{k}", label=name)
        acc = [(s, r["val_match_acc"]) for s, r in zip(steps, val) if "val_match_acc" in r]
        if acc:
            axes[1].plot(*zip(*acc), "o-", ms=3, color=f"C{k}", label=name)
        if chained and val:
            offset = steps[-1]
    if a.constant is not None:
        axes[0].axhline(a.constant, color="k", ls=":", lw=1, label="constant direction")
    axes[0].set_ylabel("val direction term (1 - cos)")
    axes[1].set_ylabel("val match accuracy (within one patch)")
    axes[1].set_ylim(0, 1.02)
    for ax in axes:
        ax.set_xlabel("optimiser steps (stages chained)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
