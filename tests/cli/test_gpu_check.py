"""benchmarks/gpu_check.py (issue 17) in its quick mode on whatever this machine has: every
section reports, what it could not run is marked skipped with a reason, the CPU figures are
positive numbers, and the exit status is 0."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks/gpu_check.py"
SECTIONS = ("env", "egl", "render", "train", "inference", "fit", "ddp", "datagen", "estimate")


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu-check")
    env = dict(os.environ, CNSDATA_CACHE=str(out / "cache"))
    p = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(out)], capture_output=True, text=True,
                       env=env, timeout=400, cwd=ROOT)
    return p, out


def test_quick_run_exits_0_and_writes_json_and_markdown(quick_run):
    p, out = quick_run
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    report = json.loads((out / "gpu_check.json").read_text())
    assert report["complete"] and report["plan"] == "quick"
    assert "# Accelerator check" in (out / "gpu_check.md").read_text()
    assert set(report["sections"]) == set(SECTIONS)
    for name, sec in report["sections"].items():
        assert sec["status"] in ("ok", "partial", "skipped"), (name, sec.get("error"))
        assert isinstance(sec["seconds"], (int, float)) and sec["seconds"] >= 0
        if sec["status"] == "skipped":
            assert sec.get("reason") or sec.get("skipped_parts"), name
        for part in sec.get("skipped_parts", []):
            assert part["reason"], (name, part)


def test_what_is_skipped_is_said_in_one_line(quick_run):
    p, out = quick_run
    report = json.loads((out / "gpu_check.json").read_text())
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("gpu_check: skipped")]
    if not report["cuda"]["available"]:
        assert report["cuda"]["reason"]
        assert len(lines) == 1 and "fp16" in lines[0] and "nccl" in lines[0]
        assert all(s["reason"] for s in report["skipped"])
        skipped = " ".join(s["part"] for s in report["skipped"])
        assert "fp16" in skipped and "nccl" in skipped
    else:
        assert len(lines) <= 1


def test_cpu_figures_are_positive_numbers(quick_run):
    _, out = quick_run
    S = json.loads((out / "gpu_check.json").read_text())["sections"]
    train = S["train"]["results"]["rows"]
    assert {r["amp"] for r in train} >= {"off", "bf16"}
    assert all(_positive(r["samples_per_s"]) and _positive(r["step_ms"]) and r["finite_loss"] for r in train)
    inf = S["inference"]["results"]["rows"]
    assert {r["precision"] for r in inf} >= {"fp32", "bf16"}
    assert all(_positive(r["act_fps"]) and _positive(r["forward_ms"]) and r["finite"] for r in inf)
    tiny = [row["tiny"] for row in S["render"]["results"]["rows"]]
    assert tiny and all(_positive(t["frame_ms"]) and _positive(t["rgb_ms"]) for t in tiny)
    gen = {r["renderer"]: r for r in S["datagen"]["results"]["rows"]}
    assert _positive(gen["tiny"]["pairs_per_s_steady"]) and _positive(gen["tiny"]["paper_dataset_hours"])


def test_marker_fit_and_ddp_checks_pass_on_this_machine(quick_run):
    _, out = quick_run
    report = json.loads((out / "gpu_check.json").read_text())
    checks, S = report["checks"], report["sections"]
    assert checks["tiny_marker_pinhole"] is True
    fit = S["fit"]["results"]
    assert checks["fit_resume_bit_exact"] is True and fit["comparison"]["bit_exact"]
    assert fit["resume_message"] and fit["finite_losses"]
    assert checks["ddp_nccl" if report["cuda"]["available"] else "ddp_gloo"] is True
    egl = S["egl"]["results"]
    if egl.get("egl_usable"):
        # Measured, whatever the outcome: the marker under EGL and the project's EGL load_scene.
        assert checks["egl_marker_pinhole"] in (True, False) and "load_scene" in egl
        assert isinstance(egl["software"], bool)
    else:
        assert S["egl"]["status"] == "skipped" and egl["reason"]


def test_sections_can_be_chosen_and_unknown_ones_are_refused(tmp_path):
    p = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--sections", "env,estimate", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    S = json.loads((tmp_path / "gpu_check.json").read_text())["sections"]
    assert S["env"]["status"] == "ok" and S["train"]["status"] == "skipped" and "--sections" in S["train"]["reason"]
    bad = subprocess.run([sys.executable, str(SCRIPT), "--sections", "egl,warp", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "warp" in bad.stderr


def test_the_hard_cap_writes_what_there_is_and_exits_0(tmp_path):
    # A section that never returns (a test hook): the watchdog ends the run at the cap.
    p = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--sections", "env,train", "--stall-in", "train",
                        "--hard-cap", "6", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert not report["complete"] and "hard cap" in report["aborted"]
    assert report["sections"]["env"]["status"] == "ok" and report["sections"]["train"]["status"] == "timeout"
    assert "hard cap" in p.stdout
