"""An evaluation that resumes: each finished episode is kept in the output folder as it ends.

A benchmark set takes 9-27 minutes on 2 cores and all eleven a few hours, so an eval stopped
part way (Ctrl-C, a closed laptop, a full disk) should not start again from its first episode.
``cnstrain eval --out DIR`` writes every episode it finishes to ``DIR/episodes/epNNNN.npz``
(atomically: its arrays and its scalar record), tagged with the run's key: a digest of what
decides the episode's outcome (the policy spec with its weights' sha256 and its card, the loop,
the benchmark's recipe and the episode's own spec, the package version). Run again with the
same key, the episodes already there are read back instead of run (an episode depends on nothing
but those, so the results are those of one uninterrupted run, but for ``act_seconds``); a file
of another key, or one that does not read, is run again and replaced, and once the results are
written the files of no episode of this run are removed. ``--episodes`` larger than before runs
only the new ones; one smaller reads the first ones and leaves the rest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from cnsdata.fileio import file_sha256, save_npz

from .loop import EpisodeResult

EPISODES_DIR = "episodes"
ARRAYS = ("positions", "errors", "velocities", "expert", "confidence")


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def run_key(spec, bench, loop) -> str:
    """The digest of what decides every episode's outcome but the episode itself."""
    from cnstrain import __version__

    weights = None
    if spec.neural:
        path = Path(spec.policy)
        card = path.parent / "card.json"
        weights = {"sha256": file_sha256(path), "card": card.read_text() if card.is_file() else None}
    return _digest({"spec": dataclasses.asdict(spec), "weights": weights,
                    "loop": {k: getattr(loop, k) for k in loop.__dataclass_fields__},
                    "bench": bench.recipe.hash, "version": __version__})


def episode_key(key: str, episode) -> str:
    """The run's key and the episode's own spec."""
    return _digest({"run": key, "episode": episode.to_dict()})


def episode_path(out: str | Path, index: int) -> Path:
    return Path(out) / EPISODES_DIR / f"ep{index:04d}.npz"


def save_episode(out: str | Path, key: str, result: EpisodeResult) -> Path:
    """``result`` to its file in ``out``, atomically, tagged with ``key`` (:func:`episode_key`)."""
    scalars = {f.name: getattr(result, f.name) for f in dataclasses.fields(result) if f.name not in ARRAYS}
    meta = json.dumps({"key": key, "result": scalars}, sort_keys=True, default=lambda v: v.item())  # numpy scalars
    return save_npz(episode_path(out, result.index), meta=np.array(meta),
                    **{name: np.asarray(getattr(result, name)) for name in ARRAYS})


def load_episode(out: str | Path, key: str, index: int) -> EpisodeResult | None:
    """The episode ``index`` kept in ``out`` under ``key``; None where there is none, it was run
    under another key, or its file does not read (it is then run again)."""
    path = episode_path(out, index)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta.get("key") != key or meta["result"].get("index") != index:
                return None
            return EpisodeResult(**meta["result"], **{name: f[name] for name in ARRAYS})
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile):  # a damaged file: run it again
        return None



def prune_episodes(out: str | Path, key_of) -> None:
    """Remove the kept episodes of ``out`` that are not this run's: those ``key_of(index)``
    (the run's :func:`episode_key` of an episode of its benchmark, None beyond it) does not
    read back, so every file left belongs to the results just written (or to later episodes
    of the same run)."""
    d = Path(out) / EPISODES_DIR
    for p in sorted(d.glob("ep*.npz")) if d.is_dir() else []:
        index = int(p.stem[2:]) if p.stem[2:].isdigit() else None
        key = None if index is None else key_of(index)
        if key is None or load_episode(out, key, index) is None:
            p.unlink(missing_ok=True)
