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


class KeptEpisodes:
    """The episodes of ``out`` kept for the run of ``spec`` on ``bench`` with ``loop``:
    :meth:`load` reads back those of its key, :meth:`save` keeps one as it ends, :meth:`prune`
    removes the files that are not its own once its results are written."""

    def __init__(self, out: str | Path, spec, bench, loop):
        self.out = Path(out)
        run = run_key(spec, bench, loop)
        self.keys = [episode_key(run, e) for e in bench.episodes]

    def load(self, n: int) -> dict[int, EpisodeResult]:
        """The first ``n`` episodes' results kept under this run's key, by index."""
        return {i: r for i in range(n) if (r := self._read(i, arrays=True)) is not None}

    def save(self, result: EpisodeResult) -> Path:
        """``result`` to its file, atomically, tagged with its key."""
        scalars = {f.name: getattr(result, f.name) for f in dataclasses.fields(result) if f.name not in ARRAYS}
        meta = json.dumps({"key": self.keys[result.index], "result": scalars}, sort_keys=True,
                          default=lambda v: v.item())  # numpy scalars
        return save_npz(episode_path(self.out, result.index), meta=np.array(meta),
                        **{name: np.asarray(getattr(result, name)) for name in ARRAYS})

    def prune(self) -> None:
        """Remove the files of ``out/episodes`` that hold no episode of this run (another key, or
        an index past its benchmark, or a file that does not read)."""
        d = self.out / EPISODES_DIR
        for p in sorted(d.glob("ep*.npz")) if d.is_dir() else []:
            index = int(p.stem[2:]) if p.stem[2:].isdigit() else None
            if index is None or self._read(index, arrays=False) is None:
                p.unlink(missing_ok=True)

    def _read(self, index: int, arrays: bool):
        """The kept episode ``index`` if its file reads and carries this run's key (its result,
        or True where ``arrays`` is False: its record alone is read), else None."""
        path = episode_path(self.out, index)
        if index >= len(self.keys) or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as f:
                meta = json.loads(str(f["meta"]))
                if meta.get("key") != self.keys[index] or meta["result"].get("index") != index:
                    return None
                return EpisodeResult(**meta["result"], **{name: f[name] for name in ARRAYS}) if arrays else True
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile):  # damaged: run it again
            return None
