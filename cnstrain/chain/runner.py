"""Running a chain: each step as a subprocess of its ordinary command, skipped when its output
is complete for the same inputs.

A step's **key** is the sha256 of its command line, the hash of the resolved recipe it runs and,
for every path it reads, the key of the earlier step that wrote it (or, for a path no step
writes, the content of its file: a dataset's manifest, a policy's weights and card, a file's
bytes). Equal keys mean equal outputs, since every command is deterministic in its inputs; no
timestamp is read. Before a step runs, its record ``runs/chains/NAME/steps/STEP.json`` is
written with the key and ``status = "running"``; after the command succeeds and its output is
complete by the command's own account, ``status = "done"`` with its wall time and the digest of
what it made (:mod:`cnstrain.chain.provenance`; the key says what a step was asked to do, the
digest what it did). So:

- key and record agree, status done, output complete: the step is skipped;
- a step that was interrupted (Ctrl-C, a kill, a failure) runs again, and the command resumes
  (generate, fit and dagger continue into their output; export and eval write it anew);
- a resuming step whose key changed while its output exists is refused with one line: the
  command would continue into an output made from other inputs. Delete the output to rebuild.

The log of each step is ``runs/chains/NAME/logs/NN-STEP.log`` (appended at every attempt).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import hashlib
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_text, file_sha256, name_failed_write

from .provenance import output_digest
from .recipe import load_chain_recipe
from .steps import Step, build_steps, norm, within

STATE_ROOT = Path("runs") / "chains"
GRACE_S = 5.0
"""After Ctrl-C (which the terminal sends to the step's command too), how long the command is
given to stop by itself before it is sent the signal."""
STOP_S = 60.0
"""How long a signalled command is given to unwind (a fit stops its DAgger collectors) before
it is killed."""


class Interrupted(Exception):
    """The chain was stopped (SIGINT or SIGTERM) while a step ran."""


def _terminated(signum, frame):
    raise Interrupted()


# ------------------------------------------------------------------------------ keys and records


def content_digest(path: str) -> str:
    """What a path no step writes contributes to a key: a dataset's manifest, an eval folder's
    results.json, a policy's or run's weights (and card), a file's bytes."""
    from cnstrain.checkpoint import model_file

    p = Path(path)
    if p.is_file():
        return file_sha256(p)
    if not p.exists():
        return "absent"
    for name in ("dataset.json", "results.json"):
        if (p / name).is_file():
            return file_sha256(p / name)
    try:
        weights = model_file(p)
    except UserError:
        return "folder"
    card = p / "card.json"
    return file_sha256(weights) + (file_sha256(card) if card.is_file() else "")


def step_key(step: Step, written_by: dict[str, str]) -> str:
    """``written_by``: output path -> key of the earlier step that writes it."""
    inputs = {}
    for p in step.inputs:
        producer = [k for out, k in written_by.items() if within(p, out)]
        inputs[norm(p)] = producer[-1] if producer else content_digest(p)
    blob = json.dumps({"argv": step.argv, "recipe": step.recipe_hash, "inputs": inputs}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass
class Record:
    key: str
    status: str
    """running, done or failed."""
    command: str
    log: str
    wall_s: float = 0.0
    finished: str = ""
    output_digest: str = ""
    """What the step made (:mod:`cnstrain.chain.provenance`), recorded when it is done."""

    def write(self, path: Path) -> None:
        atomic_write_text(path, json.dumps(self.__dict__, indent=1, sort_keys=True) + "\n")

    @staticmethod
    def read(path: Path) -> Record | None:
        try:
            fields = json.loads(path.read_text())
            return Record(**{k: v for k, v in fields.items() if k in Record.__dataclass_fields__})
        except (OSError, ValueError, TypeError):
            return None


def duration(seconds: float) -> str:
    """'4.2 s', '3 min 7 s', '1 h 24 min'."""
    s = round(seconds)
    if seconds < 60:
        return f"{seconds:.1f} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


# ------------------------------------------------------------------------------ the chain


@dataclass
class Outcome:
    step: Step
    status: str
    """ran, skipped, failed, interrupted, or (dry run) to run."""
    wall_s: float | None
    """This invocation's wall time; for a skipped step, the time it took when it ran."""


class Chain:
    """A chain recipe's steps and its state folder (records and logs)."""

    def __init__(self, path: str | Path, state_root: Path = STATE_ROOT):
        self.path = Path(path)
        self.recipe = load_chain_recipe(self.path)
        self.steps = build_steps(self.recipe, self.path)
        self.state = state_root / self.recipe.name

    def record_path(self, step: Step) -> Path:
        return self.state / "steps" / f"{step.name}.json"

    def log_path(self, step: Step) -> Path:
        return self.state / "logs" / f"{step.number:02d}-{step.name}.log"

    def line(self, step: Step, text: str) -> None:
        print(f"[{step.number:{len(str(len(self.steps)))}d}/{len(self.steps)}] {step.name}: {text}", flush=True)

    def decide(self, step: Step, key: str) -> tuple[str, Record | None]:
        """'skip', 'run', or 'refuse' (a resuming step's inputs changed under its output)."""
        rec = Record.read(self.record_path(step))
        if rec is not None and rec.key == key and rec.status == "done" and step.complete():
            return "skip", rec
        if step.resumes and rec is not None and rec.key != key and Path(step.output).exists():
            return "refuse", rec
        return "run", rec

    def run(self, dry_run: bool = False) -> list[Outcome]:
        """Run (or with ``dry_run`` print) the steps in order; returns one outcome a step. A
        failing step raises a one-line UserError naming it and its log; SIGINT or SIGTERM
        during a step raises :class:`Interrupted` after the command has stopped."""
        written_by: dict[str, str] = {}
        outcomes = []
        if dry_run:
            print(f"# chain {self.recipe.name}: {len(self.steps)} steps; records and logs in {self.state}")
        for step in self.steps:
            key = step_key(step, written_by)
            written_by[norm(step.output)] = key
            what, rec = self.decide(step, key)
            refusal = (f"step {step.number} ({step.name}): its recipe or inputs changed since {step.output} was made "
                       f"(key {rec.key[:12]}, now {key[:12]}); delete {step.output} to rebuild it") if what == "refuse" else ""
            if refusal and not dry_run:
                raise UserError(refusal, self.path)
            if dry_run:
                note = {"skip": f"done in {duration(rec.wall_s) if rec else ''}, skipped", "run": "to run",
                        "refuse": f"refused: {refusal}"}[what]
                print(f"# [{step.number}/{len(self.steps)}] {step.name}: {note}\n{shlex.join(step.argv)}")
                outcomes.append(Outcome(step, "skipped" if what == "skip" else "to run", rec.wall_s if rec else None))
                continue
            if what == "skip":
                if not rec.output_digest:  # done before digests were recorded
                    rec.output_digest = output_digest(step.kind, step.output) or ""
                    rec.write(self.record_path(step))
                self.line(step, f"done before (in {duration(rec.wall_s)}), skipped")
                outcomes.append(Outcome(step, "skipped", rec.wall_s))
                continue
            outcomes.append(self.run_step(step, key))
        return outcomes

    def run_step(self, step: Step, key: str) -> Outcome:
        log = self.log_path(step)
        log.parent.mkdir(parents=True, exist_ok=True)
        record = Record(key, "running", shlex.join(step.argv), str(log))
        record.write(self.record_path(step))
        self.line(step, f"running `{shlex.join(step.argv)}` (log {log})")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        t0 = time.monotonic()
        with open(log, "ab", buffering=0) as f:  # unbuffered: a failed write fails here, not again at close
            try:
                f.write(f"== {datetime.datetime.now().isoformat(timespec='seconds')}: {record.command}\n".encode())
            except OSError as exc:  # a full disk: name the log, as the step's own writes name theirs
                name_failed_write(exc, log)
                raise
            proc = subprocess.Popen([sys.executable, "-m", *step.argv], stdout=f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env)
            rc = _wait(proc)
        record.wall_s = time.monotonic() - t0
        record.finished = datetime.datetime.now().isoformat(timespec="seconds")
        problem = f"failed (exit {rc})" if rc else (None if step.complete() else "ended without a complete output")
        if problem:
            record.status = "failed"
            record.write(self.record_path(step))
            raise UserError(f"step {step.number}/{len(self.steps)} ({step.name}) {problem}: {_last_line(log)} "
                            f"(log: {log})")
        record.status = "done"
        record.output_digest = output_digest(step.kind, step.output) or ""
        record.write(self.record_path(step))
        self.line(step, f"ran in {duration(record.wall_s)}")
        return Outcome(step, "ran", record.wall_s)


def _wait(proc: subprocess.Popen) -> int:
    """Wait for the step's command; on SIGINT or SIGTERM, see that it stops, then raise
    :class:`Interrupted`. Ctrl-C at a terminal reaches the command as well (one process
    group), so it is first given time to stop by itself; a SIGTERM sent to the chain alone is
    passed on at once."""
    try:
        return proc.wait()
    except (KeyboardInterrupt, Interrupted) as exc:
        sig = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
        try:
            proc.wait(timeout=GRACE_S if sig == signal.SIGINT else 0.01)
        except subprocess.TimeoutExpired:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=STOP_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise Interrupted() from None


def _last_line(log: Path) -> str:
    lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


def summary_table(outcomes: list[Outcome]) -> str:
    rows = ["| # | step | status | wall time | output |", "|---|---|---|---|---|"]
    for o in outcomes:
        wall = "" if o.wall_s is None else duration(o.wall_s)
        status = "skipped (done before)" if o.status == "skipped" else o.status
        rows.append(f"| {o.step.number} | {o.step.name} | {status} | {wall} | {o.step.output} |")
    ran = [o.wall_s for o in outcomes if o.status == "ran"]
    known = [o.wall_s for o in outcomes if o.status in ("ran", "skipped") and o.wall_s is not None]
    rows.append("")
    rows.append(f"{len(ran)} ran ({duration(sum(ran))}), {sum(o.status == 'skipped' for o in outcomes)} skipped; "
                f"the chain's steps took {duration(sum(known))} in all, as recorded")
    return "\n".join(rows) + "\n"


@contextlib.contextmanager
def _locked(chain: Chain):
    """One run of a chain at a time: a second is refused with one line."""
    chain.state.mkdir(parents=True, exist_ok=True)
    with open(chain.state / ".lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"another cnstrain chain is running this chain (lock {chain.state / '.lock'})",
                            chain.path) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_chain(path: str | Path, dry_run: bool = False) -> int:
    chain = Chain(path)
    if not dry_run:
        print(f"cnstrain chain: {chain.recipe.name}, {len(chain.steps)} step{'s' * (len(chain.steps) != 1)}; records and logs in {chain.state}",
              flush=True)
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        with contextlib.nullcontext() if dry_run else _locked(chain):
            outcomes = chain.run(dry_run)
    except (Interrupted, KeyboardInterrupt):
        running = [s for s in chain.steps if (r := Record.read(chain.record_path(s))) and r.status == "running"]
        where = f" during step {running[-1].number} ({running[-1].name}; log {chain.log_path(running[-1])})" if running else ""
        print(f"cnstrain chain: interrupted{where}; run the same command again to go on from there", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if not dry_run:
        table = summary_table(outcomes)
        atomic_write_text(chain.state / "summary.md", f"# chain {chain.recipe.name}\n\n{table}")
        print("\n" + table, end="")
    return 0
