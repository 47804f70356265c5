"""DAgger beside the trainer (``[dagger] enabled``): the paper's second sampling process.

Rank 0 creates the DAgger dataset's manifest (:func:`prepare_dagger`), starts ``cnstrain
dagger`` with the ``[dagger]`` table's settings as its command line (:func:`start_collectors`,
output appended to ``RUN/dagger.log``) and stops it when training ends, however it ends
(:func:`stop_collectors`). The collectors read the run's checkpoints; the trainer reads their
shards through the live ``[[data.sources]]`` entry of the same directory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import torch

from cnsdata.errors import UserError

from ..recipe import TrainRecipe


def trainer_threads(recipe: TrainRecipe, device: torch.device) -> int:
    """torch intra-op threads for the trainer (0: leave torch's default): ``train.threads``,
    or with collectors on the CPU the cores less one per collector.

    The collectors render and run the policy on the same cores: leave them theirs.
    Oversubscribed, the trainer's thread pool stalls whenever one thread is preempted
    (measured beside one collector on 2 cores: 6.6 samples/s with 2 threads, 33 with 1)."""
    if recipe.train.threads:
        return recipe.train.threads
    if recipe.dagger.enabled and device.type == "cpu":
        return max(1, (os.cpu_count() or 1) - recipe.dagger.workers)
    return 0


def prepare_dagger(recipe: TrainRecipe) -> None:
    """Create the DAgger dataset's (empty) manifest, so the loader can list the live source
    before the first shard arrives. ``dagger.out`` must be a live ``[[data.sources]]`` entry."""
    from cnsdata.dataset.dagger import ensure_manifest, load_dagger_recipe
    from cnsdata.storage import open_root, parse_storage_options, same_location

    dg = recipe.dagger
    if not any(same_location(s.path, dg.out) and s.live for s in recipe.data.sources):
        raise UserError(f"dagger.out {dg.out!r} must also be a [[data.sources]] entry with live = true")
    data_recipe, settings = load_dagger_recipe(dg.recipe)
    out = open_root(dg.out, parse_storage_options(recipe.data.storage_options))
    if out.is_local:
        out.path.mkdir(parents=True, exist_ok=True)
    ensure_manifest(out, data_recipe, settings)


def collector_command(recipe: TrainRecipe, run_dir: Path) -> list[str]:
    """The ``cnstrain dagger`` command line of the recipe's ``[dagger]`` table for ``run_dir``."""
    dg = recipe.dagger
    cmd = [sys.executable, "-m", "cnstrain", "dagger", "--run", str(run_dir), "--out", dg.out, "--recipe", dg.recipe,
           "--workers", str(dg.workers)]
    if dg.episodes:
        cmd += ["--episodes", str(dg.episodes)]
    for item in recipe.data.storage_options:
        cmd += ["--storage-option", item]
    return cmd


def start_collectors(recipe: TrainRecipe, run_dir: Path) -> list:
    """Start the DAgger collector processes beside the trainer; they wait for the run's first
    checkpoint. Returns what :func:`stop_collectors` takes."""
    run_dir.mkdir(parents=True, exist_ok=True)
    log = open(run_dir / "dagger.log", "a")
    return [(subprocess.Popen(collector_command(recipe, run_dir), stdout=log, stderr=subprocess.STDOUT), log)]


def stop_collectors(collectors: list, grace_s: float = 10.0) -> None:
    """Stop the collectors (SIGTERM, then SIGKILL after ``grace_s``): at most their
    unfinished shards are lost."""
    for proc, log in collectors:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except Exception:
                proc.kill()
                proc.wait()
        log.close()
