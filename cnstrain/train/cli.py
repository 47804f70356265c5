"""``cnstrain fit RECIPE [--run-dir DIR] [--set k=v ...] [--no-progress]``."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from cnsdata.config import add_set_argument

from ..recipe import load_train_recipe
from .trainer import fit


def configure_parser(p) -> None:
    p.add_argument("recipe", help="training recipe (TOML), e.g. recipes/train/tiny-P.toml")
    p.add_argument("--run-dir", default=None, help="run directory (default runs/NAME); an existing one resumes")
    add_set_argument(p)
    p.add_argument("--no-progress", action="store_true")


def exit_on_sigterm() -> None:
    """SIGTERM (a scheduler's stop, or the DAgger test's) unwinds like Ctrl-C: the collectors
    started by this run are stopped on the way out. Checkpoints already written stay."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))


def run(args) -> int:
    exit_on_sigterm()
    recipe = load_train_recipe(args.recipe, args.set)
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / recipe.name
    fit(recipe, run_dir, progress=not args.no_progress)
    return 0
