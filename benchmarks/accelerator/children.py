"""Child processes. A child is benchmarks/gpu_check.py with --child NAME: it writes its result
JSON to --child-out as it goes, so a crash (EGL segfaults) or a timeout still leaves what was
done before it. The children themselves live with their sections (``sections.CHILDREN``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from cnsdata.fileio import atomic_write_text

from .util import ROOT, SCRIPT, describe_exc, now, rc_text, tail


class ChildResult:
    def __init__(self, rc, timed_out, seconds, stdout, stderr, result):
        self.rc, self.timed_out, self.seconds = rc, timed_out, seconds
        self.stdout, self.stderr, self.result = stdout, stderr, result

    @property
    def ok(self) -> bool:
        return self.rc == 0 and not self.timed_out

    def problem(self) -> str | None:
        if self.ok:
            return None
        if self.timed_out:
            return f"timed out after {self.seconds:.0f} s"
        err = self.result.get("error") if isinstance(self.result, dict) else None
        return f"{rc_text(self.rc)}" + (f": {err}" if err else f"; stderr: {tail(self.stderr, 300)!r}")


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill the child and what it started (its own session, made for it by start_new_session)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Children:
    """The child processes in flight, so the hard cap can end them. Their output goes to files
    (many children at once cannot block on full pipes)."""

    def __init__(self, tmp: Path):
        self.live: dict = {}
        self.lock = threading.Lock()
        self.tmp, self.n = tmp, 0

    def start(self, cmd, env=None, cwd=None) -> subprocess.Popen:
        with self.lock:
            self.n += 1
            base = self.tmp / f"proc-{self.n:03d}"
        logs = (open(f"{base}.out", "w+", errors="replace"), open(f"{base}.err", "w+", errors="replace"))
        proc = subprocess.Popen(cmd, stdout=logs[0], stderr=logs[1], stdin=subprocess.DEVNULL, start_new_session=True,
                                env=env, cwd=cwd or ROOT)
        with self.lock:
            self.live[proc] = logs
        return proc

    def wait(self, proc, timeout: float) -> tuple[str, str, bool]:
        try:
            proc.wait(timeout=max(1.0, timeout))
            timed_out = False
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            proc.wait()
            timed_out = True
        with self.lock:
            logs = self.live.pop(proc)
        texts = []
        for f in logs:
            f.seek(0)
            texts.append(f.read())
            f.close()
        return texts[0], texts[1], timed_out

    def kill_all(self) -> None:
        with self.lock:
            for proc in list(self.live):
                _kill_group(proc)


def child_cmd(name: str, args: dict, out: Path) -> list[str]:
    return [sys.executable, str(SCRIPT), "--child", name, "--child-args", json.dumps(args),
            "--child-out", str(out)]


def run_cmd(children: Children, cmd, timeout: float, env=None) -> ChildResult:
    t0 = now()
    proc = children.start(cmd, env=env)
    out, err, timed_out = children.wait(proc, timeout)
    return ChildResult(proc.returncode, timed_out, now() - t0, out, err, {})


def read_child_out(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _flush_c_stdio() -> None:
    """The EGL plugin prints with C stdio, block-buffered into a pipe: flush it now."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except Exception:
        pass
    sys.stdout.flush()


def child_main(fn, args: dict, out: str) -> int:
    """Run the child ``fn`` (one of ``sections.CHILDREN``), saving its result as it goes."""
    result: dict = {}

    def save():
        atomic_write_text(out, json.dumps(result))

    try:
        fn(args, result, save)
    except BaseException as e:  # noqa: BLE001 - recorded for the parent
        result["error"] = describe_exc(e)
        save()
        return 1
    save()
    return 0
