"""Checkpoints of a training run: complete or absent, never half-written.

``RUN/checkpoints/step-00000100/`` holds ``model.safetensors`` (weights + model config),
``optimizer.pt``, ``scaler.pt`` (fp16 only), ``rng.pt``, and ``trainer.json`` (step, loader
position, best validation loss, the resolved recipe). It is written as a temporary folder,
fsynced, marked ``COMPLETE`` last, and renamed into place; only folders with the marker count.
The last ``keep_last`` and the best (lowest validation loss) are kept. Every ``.pt`` file holds
tensors and plain containers only and loads with ``torch.load(weights_only=True)``.

With ``train.checkpoint_store`` (an object-store URL) every checkpoint is also uploaded there,
``URL/checkpoints/step-N/FILE``, its ``COMPLETE`` marker last (:func:`push_checkpoint`; pruned
alike, the marker deleted first), and a run that starts where its run directory has no newer
checkpoint (another node, a lost disk) downloads the store's latest complete one first
(:func:`pull_checkpoint`). The store then holds what resuming needs; metrics, TensorBoard
files and plots stay in the local run directory.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import torch

from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_bytes, fsync_dir, fsync_file

MARKER = "COMPLETE"
PREFIX = "step-"


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def step_of(path: Path) -> int:
    return int(path.name[len(PREFIX):])


def is_checkpoint_name(name: str) -> bool:
    """Whether a folder name is a checkpoint's (``step-`` and the step's digits)."""
    return name.startswith(PREFIX) and name[len(PREFIX):].isdigit()


def complete_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and is_checkpoint_name(p.name) and (p / MARKER).is_file()]
    return sorted(found, key=step_of)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = complete_checkpoints(run_dir)
    return found[-1] if found else None


def model_file(path: str | Path) -> Path:
    """A run directory (its latest complete checkpoint), a checkpoint folder or a
    model.safetensors file -> the model.safetensors to load; UserError otherwise."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.exists():
        raise UserError("no such run, checkpoint or weights file", p)
    if (p / "model.safetensors").is_file():
        return p / "model.safetensors"
    if (p / "checkpoints").is_dir():
        ck = latest_checkpoint(p)
        if ck is None:
            raise UserError("training run has no complete checkpoint yet", p)
        return ck / "model.safetensors"
    raise UserError("directory is neither a training run (checkpoints/) nor a checkpoint (model.safetensors)", p)


def _fsync_tree(path: Path) -> None:
    """fsync every file of the folder ``path`` and the folder itself."""
    for p in path.iterdir():
        fsync_file(p)
    fsync_file(path)


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _torch_bytes(obj) -> bytes:
    """``obj`` as torch.save writes it."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def save_checkpoint(run_dir: str | Path, step: int, model, optimizer, scaler, trainer_state: dict) -> Path:
    """Write checkpoint ``step`` atomically; returns its folder."""
    from .model import save_model

    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    final = d / f"{PREFIX}{step:08d}"
    tmp = d / f".tmp-{PREFIX}{step:08d}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_model(model, tmp / "model.safetensors")
        # torch.save straight to a file on a full disk raises an unnamed RuntimeError; through
        # bytes, a failed write is an OSError naming its file
        atomic_write_bytes(tmp / "optimizer.pt", _torch_bytes(optimizer.state_dict()), durable=False)
        if scaler is not None and scaler.is_enabled():
            atomic_write_bytes(tmp / "scaler.pt", _torch_bytes(scaler.state_dict()), durable=False)
        atomic_write_bytes(tmp / "rng.pt", _torch_bytes(rng_state()), durable=False)
        atomic_write_bytes(tmp / "trainer.json", json.dumps(trainer_state, indent=1, sort_keys=True).encode(), durable=False)
        atomic_write_bytes(tmp / MARKER, f"{step}\n".encode(), durable=False)
        _fsync_tree(tmp)
    except BaseException as exc:  # nothing half-written stays; the earlier checkpoints are untouched
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            exc.filename = str(final)  # the checkpoint that could not be written, not its temporary folder
        raise
    if final.exists():  # an earlier, superseded write of the same step
        shutil.rmtree(final)
    os.replace(tmp, final)  # a folder: written whole above, renamed into place here
    fsync_dir(d)
    return final


def load_checkpoint(path: Path, model, optimizer, scaler) -> dict:
    """Restore model, optimiser, scaler and RNG states in place; returns trainer.json."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not (path / MARKER).is_file():
        raise UserError("checkpoint is incomplete (no COMPLETE marker)", path)
    name = "model.safetensors"
    try:
        model.load_state_dict(load_file(str(path / name)))
        name = "optimizer.pt"
        optimizer.load_state_dict(torch.load(path / name, weights_only=True))
        name = "scaler.pt"
        if scaler is not None and scaler.is_enabled() and (path / name).is_file():
            scaler.load_state_dict(torch.load(path / name, weights_only=True))
        name = "rng.pt"
        set_rng_state(torch.load(path / name, weights_only=True))
        name = "trainer.json"
        return json.loads((path / name).read_text())
    except (OSError, RuntimeError, ValueError, KeyError, SafetensorError) as exc:
        first = (str(exc).strip().splitlines() or [""])[0].split(". ")[0]  # torch's reader adds paragraphs of advice
        raise UserError(f"checkpoint does not load: {name} ({type(exc).__name__}: {first})", path) from None


def prune(run_dir: str | Path, keep_last: int, best_step: int | None) -> None:
    """Delete complete checkpoints beyond the last ``keep_last`` (never the best), and stale
    temporary folders left by a kill during writing."""
    d = checkpoint_dir(run_dir)
    found = complete_checkpoints(run_dir)
    for p in found[:-keep_last] if keep_last else found:
        if best_step is None or step_of(p) != best_step:
            shutil.rmtree(p, ignore_errors=True)
    for p in d.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)


# ------------------------------------------------------------------ a copy in an object store


def store_checkpoints(store) -> list[str]:
    """Names (``step-N``) of the complete checkpoints in a store root, oldest first."""
    names = {k.split("/", 1)[0] for k in store.find("checkpoints") if k.endswith(f"/{MARKER}")}
    return sorted((n for n in names if is_checkpoint_name(n)), key=lambda n: int(n[len(PREFIX):]))


def push_checkpoint(store, ckpt: Path) -> None:
    """Upload the complete checkpoint folder ``ckpt`` to the store root: each file whole, the
    ``COMPLETE`` marker last, so that the store counts it only once all of it is there."""
    rel = f"checkpoints/{ckpt.name}"
    for p in sorted(ckpt.iterdir()):
        if p.name != MARKER:
            store.write_bytes(f"{rel}/{p.name}", p.read_bytes())
    store.write_bytes(f"{rel}/{MARKER}", (ckpt / MARKER).read_bytes())


def prune_store(store, keep: set[str]) -> None:
    """Delete the store's checkpoints not named in ``keep`` (the marker first: a checkpoint
    being deleted is never complete)."""
    for name in store_checkpoints(store):
        if name not in keep:
            files = store.find(f"checkpoints/{name}")
            store.delete(f"checkpoints/{name}/{MARKER}")
            for f in files:
                if f != MARKER:
                    store.delete(f"checkpoints/{name}/{f}")


def pull_checkpoint(store, run_dir: str | Path) -> Path | None:
    """Download the store's latest complete checkpoint into the run directory when it is newer
    than the run's own latest (or the run has none); returns its folder, or None when nothing
    was newer. Written as a temporary folder and renamed, like a saved checkpoint."""
    names = store_checkpoints(store)
    local = latest_checkpoint(run_dir)
    if not names or (local is not None and step_of(local) >= int(names[-1][len(PREFIX):])):
        return None
    name = names[-1]
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    final, tmp = d / name, d / f".tmp-pull-{name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for f in store.find(f"checkpoints/{name}"):
        if "/" not in f:
            (tmp / f).write_bytes(store.read_bytes(f"checkpoints/{name}/{f}"))
    _fsync_tree(tmp)
    if final.exists():  # another rank on this machine pulled it first, or an incomplete local one
        if (final / MARKER).is_file():
            shutil.rmtree(tmp)
            return final
        shutil.rmtree(final)
    os.replace(tmp, final)
    fsync_dir(d)
    return final
