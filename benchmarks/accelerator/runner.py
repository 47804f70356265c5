"""The run: sections in order, each with its time budget and record; the hard cap's watchdog;
gpu_check.json and gpu_check.md written after every section."""

from __future__ import annotations

import datetime
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

from cnsdata.fileio import atomic_write_text

from .children import ChildResult, Children, child_cmd, read_child_out
from .plan import SECTIONS, make_plan
from .report import render_markdown
from .util import ROOT, cuda_status, describe_exc, now


class Section:
    """One section's record and time budget; parts it could not run are noted with a reason."""

    def __init__(self, runner, name: str, budget: float):
        self.runner, self.name, self.budget = runner, name, budget
        self.t0 = now()
        self.deadline = min(self.t0 + budget, runner.hard_deadline - runner.reserve)
        self.record = {"status": "running", "budget_s": budget, "seconds": None, "results": {}}
        self.results = self.record["results"]

    def left(self) -> float:
        return self.deadline - now()

    def skip(self, part: str, reason: str) -> None:
        self.record.setdefault("skipped_parts", []).append({"part": part, "reason": reason})
        self.runner.skipped.append((f"{self.name}: {part}", reason))

    def not_measured(self, part: str, reason: str = "section budget spent") -> None:
        self.record.setdefault("not_measured", []).append({"part": part, "reason": reason})


class Runner:
    def __init__(self, args):
        self.args = args
        self.start = now()
        self.hard_cap = float(args.hard_cap)
        self.hard_deadline = self.start + self.hard_cap
        self.reserve = min(8.0, 0.1 * self.hard_cap)  # sections end this long before the cap
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix="gpu-check-"))
        self.children = Children(self.tmp)
        self.lock = threading.RLock()
        self.skipped: list[tuple[str, str]] = []
        self.checks: dict = {}
        self.current: Section | None = None
        self.cuda, self.cuda_reason = cuda_status()
        threads = args.threads if args.threads is not None else (1 if args.quick else 0)
        if threads:
            import torch

            torch.set_num_threads(threads)
        self.plan = make_plan(args.quick, self.cuda)
        self.selected = [s.strip() for s in args.sections.split(",")] if args.sections else list(SECTIONS)
        self.egl: dict = {}
        self.report = {
            "script": "benchmarks/gpu_check.py", "format": 1, "argv": sys.argv[1:],
            "started": datetime.datetime.now().isoformat(timespec="seconds"), "plan": self.plan.name,
            "hard_cap_s": self.hard_cap, "cuda": {"available": self.cuda, "reason": self.cuda_reason},
            "sections": {}, "skipped": [], "checks": self.checks, "complete": False,
        }
        self.n_child = 0

    # -- children

    def child(self, sec: Section, name: str, args: dict, timeout: float | None = None) -> ChildResult:
        self.n_child += 1
        out = self.tmp / f"child-{self.n_child:03d}-{name}.json"
        timeout = sec.left() if timeout is None else min(timeout, sec.left())
        t0 = now()
        proc = self.children.start(child_cmd(name, args, out), env=self.child_env())
        stdout, stderr, timed_out = self.children.wait(proc, timeout)
        return ChildResult(proc.returncode, timed_out, now() - t0, stdout, stderr, read_child_out(out))

    def child_env(self) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        return env

    # -- writing

    def finish_report(self) -> None:
        self.report["skipped"] = [{"part": p, "reason": r} for p, r in self.skipped]
        self.report["total_seconds"] = round(now() - self.start, 2)

    def write(self) -> None:
        with self.lock:
            self.finish_report()
            data = json.dumps(self.report, indent=1, sort_keys=False, default=str)
            atomic_write_text(self.out / "gpu_check.json", data)
            try:
                md = render_markdown(self.report)
            except Exception as e:  # the JSON is what counts
                md = f"# Accelerator check\n\nmarkdown failed: {describe_exc(e)}\n"
            (self.out / "gpu_check.md").write_text(md)

    def abort(self, why: str) -> None:
        """The hard cap: end the children, write what there is, leave."""
        got = self.lock.acquire(timeout=5)
        try:
            self.children.kill_all()
            if self.current is not None and self.current.record["status"] == "running":
                self.current.record.update(status="timeout", error=why, seconds=round(now() - self.current.t0, 2))
            self.report["aborted"] = why
            for name in SECTIONS:
                self.report["sections"].setdefault(name, {"status": "skipped", "reason": f"not reached: {why}",
                                                          "seconds": 0.0, "results": {}})
            self.write()
            shutil.rmtree(self.tmp, ignore_errors=True)
            print(f"gpu_check: {why}; wrote {self.out}/gpu_check.json", flush=True)
        finally:
            if got:
                self.lock.release()
        os._exit(0)

    # -- the run

    def run(self) -> int:
        watchdog = threading.Timer(max(0.0, self.hard_deadline - now()), self.abort,
                                   args=(f"hard cap of {self.hard_cap:.0f} s reached",))
        watchdog.daemon = True
        watchdog.start()
        try:
            for name in SECTIONS:
                self.run_section(name)
            self.report["complete"] = True
        except KeyboardInterrupt:
            self.children.kill_all()
            self.report["aborted"] = "interrupted"
        finally:
            watchdog.cancel()
            self.write()
            shutil.rmtree(self.tmp, ignore_errors=True)
        self.print_summary()
        failed = [k for k, v in self.checks.items() if v is False]
        errors = [k for k, v in self.report["sections"].items() if v["status"] in ("error", "timeout")]
        return 1 if self.args.strict and (failed or errors) else 0

    def run_section(self, name: str) -> None:
        sec = Section(self, name, float(self.plan.budgets[name]))
        with self.lock:
            self.report["sections"][name] = sec.record
            self.current = sec
        if name not in self.selected:
            sec.record.update(status="skipped", reason="not selected (--sections)", seconds=0.0)
            return
        if sec.left() < min(3.0, self.reserve):
            sec.record.update(status="skipped", reason=f"the run's hard cap ({self.hard_cap:.0f} s) leaves no time",
                              seconds=0.0)
            self.skipped.append((name, "hard cap reached"))
            return
        print(f"gpu_check: {name} (budget {sec.budget:.0f} s) ...", flush=True)
        try:
            if name == self.args.stall_in:  # the test of the hard cap: a section that never returns
                time.sleep(10 * self.hard_cap)
            from .sections import SECTION_FUNCS

            status = SECTION_FUNCS[name](self, sec) or "ok"
            sec.record["status"] = status
            if sec.record.get("not_measured") and status == "ok":
                sec.record["status"] = "partial"
        except Exception as e:  # noqa: BLE001 - a section's failure is a result
            sec.record.update(status="error", error=describe_exc(e))
        sec.record["seconds"] = round(now() - sec.t0, 2)
        print(f"gpu_check: {name}: {sec.record['status']} in {sec.record['seconds']:.1f} s"
              + (f" ({sec.record['error']})" if sec.record.get("error") else ""), flush=True)
        self.write()

    def print_summary(self) -> None:
        checks = ", ".join(f"{k} {'pass' if v else 'FAIL' if v is False else 'n/a'}" for k, v in self.checks.items())
        print(f"gpu_check: checks: {checks or 'none'}")
        if self.skipped:
            by_reason: dict[str, list[str]] = {}
            for part, reason in self.skipped:
                by_reason.setdefault(reason, []).append(part)
            groups = [f"{', '.join(parts)} ({reason})" for reason, parts in by_reason.items()]
            print("gpu_check: skipped: " + "; ".join(groups))
        else:
            print("gpu_check: nothing skipped")
        print(f"gpu_check: {self.report['total_seconds']:.1f} s; wrote {self.out / 'gpu_check.json'} and "
              f"{self.out / 'gpu_check.md'}")
