"""``cnstrain eval --out DIR`` keeps each episode as it ends (cnstrain.evaluate.resume): run
again, it reads back the episodes of the same key instead of running them, so an eval extended
or stopped part way ends with the records of one uninterrupted run; another key, or a damaged
file, runs the episode again."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cnstrain.evaluate import evaluate_policy
from cnstrain.evaluate.bench import BenchCamera, BenchRecipe, build_benchmark, load_benchmark, write_manifest
from cnstrain.evaluate.policies import card_spec
from cnstrain.evaluate.resume import episode_path, run_key

from test_eval_cli import ROOT, _records as records_but_timing  # noqa: E402


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):  # four episodes: room to stop part way
    bench = build_benchmark(BenchRecipe(name="t-resume", seed=3, episodes=4, camera=BenchCamera(64, 64)))
    return write_manifest(bench, tmp_path_factory.mktemp("m") / "t-resume.json")


def _records(out):
    return records_but_timing(json.loads((Path(out) / "results.json").read_text()))


def _arrays(out):
    with np.load(Path(out) / "trajectories.npz") as f:
        return {k: f[k] for k in f.files}


def _same_trajectories(a, b):
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def run(manifest, out, episodes, **kw):
    return evaluate_policy("pbvs-oracle", manifest, out, workers=1, episodes=episodes, plots=False, max_steps=40, **kw)


def test_an_extended_eval_runs_only_the_new_episodes_and_ends_as_one_run(manifest, tmp_path, capsys):
    run(manifest, tmp_path / "whole", 4)
    run(manifest, tmp_path / "part", 2)
    first = episode_path(tmp_path / "part", 0).read_bytes()
    capsys.readouterr()
    run(manifest, tmp_path / "part", 4)
    assert "2 of 4 episodes kept" in capsys.readouterr().out
    assert episode_path(tmp_path / "part", 0).read_bytes() == first  # read back, not run again
    assert _records(tmp_path / "part") == _records(tmp_path / "whole")
    _same_trajectories(_arrays(tmp_path / "part"), _arrays(tmp_path / "whole"))


def test_another_key_or_a_damaged_file_runs_the_episode_again(manifest, tmp_path, capsys):
    out = tmp_path / "e"
    run(manifest, out, 2)
    capsys.readouterr()
    run(manifest, out, 2, kalman=True)  # another policy spec: nothing of the first run is kept
    assert "kept" not in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["options"]["kalman"] is True
    bad = episode_path(out, 1)
    bad.write_bytes(bad.read_bytes()[:100])
    run(manifest, out, 2, kalman=True)
    assert "1 of 2 episodes kept" in capsys.readouterr().out
    run(manifest, out, 4)  # back to the first spec, more episodes: none kept, the other run's files gone
    assert "kept" not in capsys.readouterr().out
    run(manifest, out, 1, kalman=True)
    assert "kept" not in capsys.readouterr().out
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["ep0000.npz"]
    run(manifest, out, 2, kalman=True)
    assert "1 of 2 episodes kept" in capsys.readouterr().out
    run(manifest, tmp_path / "fresh", 2, kalman=True)
    assert _records(out) == _records(tmp_path / "fresh")


def test_the_key_follows_the_policys_card_and_weights(tmp_path):
    bench = load_benchmark(ROOT / "manifests/benchmarks/sim-v1-near.json")
    pol = tmp_path / "pol"
    shutil.copytree(ROOT / "policies/cpu-P-wide1-plane", pol)
    key = lambda: run_key(card_spec(str(pol), dt=bench.recipe.loop.dt), bench, bench.recipe.loop)  # noqa: E731
    k0 = key()
    assert key() == k0
    card = json.loads((pol / "card.json").read_text())
    card["unsure"]["confidence"] = 0.2
    (pol / "card.json").write_text(json.dumps(card))
    k1 = key()
    assert k1 != k0
    w = bytearray((pol / "model.safetensors").read_bytes())
    w[-1] ^= 1  # one bit of one weight
    (pol / "model.safetensors").write_bytes(bytes(w))
    assert key() not in (k0, k1)


@pytest.fixture(scope="module")
def long_manifest(tmp_path_factory):
    """Twelve episodes: once the first is kept, eleven are left to interrupt."""
    bench = build_benchmark(BenchRecipe(name="t-resume-12", seed=5, episodes=12, camera=BenchCamera(64, 64)))
    return write_manifest(bench, tmp_path_factory.mktemp("m") / "t-resume-12.json")


def test_an_interrupted_eval_keeps_its_finished_episodes(long_manifest, tmp_path):
    out = tmp_path / "e"
    cmd = [sys.executable, "-m", "cnstrain", "eval", "--policy", "pbvs-oracle", "--bench", str(long_manifest),
           "--out", str(out), "--workers", "1", "--max-steps", "40", "--no-progress", "--no-plots"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 120
    while not episode_path(out, 0).is_file() and time.monotonic() < end and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err, err[-2000:]
    kept = sorted(p.name for p in (out / "episodes").glob("*.npz"))
    assert 1 <= len(kept) < 12 and not (out / "results.json").exists()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and f"{len(kept)} of 12 episodes kept" in r.stdout, r.stdout + r.stderr
    whole = tmp_path / "whole"
    run(long_manifest, whole, 12)
    assert _records(out) == _records(whole)
