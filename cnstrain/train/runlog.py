"""A run's metrics: ``metrics.jsonl`` (one JSON object a line, keys sorted) and TensorBoard
while training, :func:`read_metrics` and the loss curves (``plots/loss.png``) after.

Training rows carry ``step``, ``loss`` and its terms, ``lr``, ``grad_norm``, ... ; validation
rows ``step`` and the ``val_*`` values (:func:`cnstrain.train.validation.validation_loss`)."""

from __future__ import annotations

import json
from pathlib import Path

from cnsdata.fileio import atomic_write_text, name_failed_write, save_figure


class RunLog:
    """metrics.jsonl + TensorBoard, rank 0 only; a resume cuts both back to the resumed step
    so no curve is duplicated."""

    def __init__(self, run_dir: Path, start_step: int, enabled: bool):
        self.enabled = enabled
        self.path = run_dir / "metrics.jsonl"
        self.tb = None
        if not enabled:
            return
        if self.path.exists():
            kept = [ln for ln in _complete_lines(self.path.read_text()) if json.loads(ln)["step"] <= start_step]
            atomic_write_text(self.path, "".join(ln + "\n" for ln in kept))
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step + 1)
        except ImportError:  # tensorboard is optional at run time
            self.tb = None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps(row, sort_keys=True) + "\n")
        except OSError as exc:  # a full disk: a row cut short is left out on resume (_complete_lines)
            name_failed_write(exc, self.path)
            raise
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _complete_lines(text: str) -> list[str]:
    """The non-empty lines of a metrics log that were written whole: a row is appended with its
    newline, so a last line without one is a row still being written (a live run) or cut by a
    kill, and is left out."""
    lines = text.split("\n")[:-1]  # what follows the last newline is unfinished
    return [ln for ln in lines if ln.strip()]


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The rows of ``run_dir/metrics.jsonl`` in order ([] when there is none); safe to call
    while the run is writing it (a row not yet written whole is not returned)."""
    p = Path(run_dir) / "metrics.jsonl"
    return [json.loads(ln) for ln in _complete_lines(p.read_text())] if p.exists() else []


def plot_losses(run_dir: Path) -> Path | None:
    """Train (and val) curves of each loss term, and the val match accuracy when logged, to
    ``run_dir/plots/loss.png``; returns its path, or None before the first training row."""
    rows = read_metrics(run_dir)
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_loss" in r]
    if not train:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["loss", "loss_norm", "loss_dir"] + [k for k in ("loss_match", "loss_refine", "loss_vis") if k in train[0]]
    has_acc = any("val_match_acc" in r for r in val)
    fig, axes = plt.subplots(1, len(keys) + has_acc, figsize=(4.4 * (len(keys) + has_acc), 3.6))
    if has_acc:
        acc = [r for r in val if "val_match_acc" in r]
        axes[-1].plot([r["step"] for r in acc], [r["val_match_acc"] for r in acc], "o-", ms=3, label="val match accuracy")
        axes[-1].set_ylim(0, 1)
        axes[-1].set_xlabel("step")
        axes[-1].set_title("match accuracy")
        axes[-1].grid(alpha=0.3)
        axes[-1].legend(fontsize=8)
    for ax, key in zip(axes, keys):
        ax.plot([r["step"] for r in train], [r[key] for r in train], label=f"train {key}", lw=1)
        vkey = "val_" + key
        if val and vkey in val[0]:
            ax.plot([r["step"] for r in val], [r[vkey] for r in val], "o-", label=f"val {key}", ms=3)
        ax.set_xlabel("step")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    out = run_dir / "plots" / "loss.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        save_figure(fig, out, dpi=90)
    finally:
        plt.close(fig)
    return out
