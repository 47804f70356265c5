"""``cnsdata generate`` on a disk that fills up: one line naming the failure, the dataset and
the shards done; the finished shards validate; the same command, given room, completes the
dataset an uninterrupted run makes."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "recipes" / "data" / "tiny.toml"
SHARDS = 8
SETS = ["--set", f"output.num_shards={SHARDS}", "--set", "output.samples_per_shard=4", "--set", "output.samples_per_scene=2"]
SMALL_DISK = "256k"  # room for a few of the ~80 kB shards, not for eight


def _cnsdata(*args):
    return subprocess.run([sys.executable, "-m", "cnsdata", *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)


def _mount(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *args], capture_output=True, text=True)


@pytest.fixture
def small_disk(tmp_path):
    """A 256 kB tmpfs (needs root and a kernel that lets this process mount one)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    r = _mount(["-t", "tmpfs", "-o", f"size={SMALL_DISK}", "tmpfs", str(disk)])
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def _shard_hashes(dataset: Path) -> dict:
    return {s["name"]: s["sha256"] for s in json.loads((dataset / "dataset.json").read_text())["shards"]}


@pytest.mark.parametrize("workers", [1, 2])
def test_full_disk_is_one_line_and_the_same_command_resumes(small_disk, tmp_path, workers):
    out = small_disk / "d"
    command = ["generate", TINY, "--out", out, "--workers", workers, "--no-progress", *SETS]
    r = _cnsdata(*command)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stdout, r.stderr[-3000:]
    m = re.fullmatch(rf"cnsdata: error: {re.escape(str(out))}: writing the dataset failed: No space left on device"
                     rf"(?: \(.*\))?; (\d+) of {SHARDS} shards are done and kept; .*run the same command again to resume",
                     lines[0])
    assert m, lines[0]
    done = int(m.group(1))
    assert 1 <= done < SHARDS
    assert len(_shard_hashes(out)) == done

    v = _cnsdata("validate", out, "--json", "--workers", "1")
    report = json.loads(v.stdout)
    assert v.returncode == 0 and report["ok"] and report["shards_checked"] == done, v.stdout + v.stderr
    assert not report["complete"]

    assert _mount(["-o", "remount,size=16m", str(small_disk)]).returncode == 0
    r = _cnsdata(*command)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"wrote {SHARDS - done} shards" in r.stdout
    v = _cnsdata("validate", out, "--json", "--workers", "1")
    report = json.loads(v.stdout)
    assert v.returncode == 0 and report["ok"] and report["complete"], v.stdout + v.stderr

    reference = tmp_path / "reference"
    assert _cnsdata("generate", TINY, "--out", reference, "--no-progress", *SETS).returncode == 0
    assert _shard_hashes(out) == _shard_hashes(reference)
