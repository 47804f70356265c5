"""DAgger: a trainer and its collector together; shards from the trainer's own checkpoints,
consumed by the trainer, never read unfinished, and sound after the collector is killed."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cnsdata.dataset.manifest import read_manifest
from cnsdata.dataset.shards import read_shard
from cnsdata.dataset.validate import validate
from cnstrain.train import read_metrics

from netconfig import SMALL_NET  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SMALL = SMALL_NET


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny32_dataset):
    """Trainer + collector, started by one command, run until the trainer has taken DAgger
    samples (or two minutes), then stopped with SIGTERM."""
    tmp = tmp_path_factory.mktemp("dagger")
    offline = tiny32_dataset
    recipe_file = tmp / "dagger.toml"
    recipe_file.write_text((ROOT / "recipes/data/tiny-dagger.toml").read_text()
                           .replace("width = 64", "width = 32").replace("height = 64", "height = 32")
                           .replace("max_steps = 40", "max_steps = 6").replace("episodes_per_shard = 2", "episodes_per_shard = 1"))
    dg = tmp / "dg"
    run = tmp / "run"
    sets = SMALL + [
        f'data.sources=[{{path="{offline}"}}, {{path="{dg}", live=true}}]',
        f'dagger.out="{dg}"', f'dagger.recipe="{recipe_file}"',
        "train.steps=100000", "train.checkpoint_every=10", "data.rescan_every=10", "data.epoch_samples=16",
    ]
    cmd = [sys.executable, "-m", "cnstrain", "fit", str(ROOT / "recipes/train/tiny-P-dagger.toml"), "--run-dir", str(run), "--no-progress"]
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            rows = [r for r in read_metrics(run) if "source_samples" in r] if (run / "metrics.jsonl").exists() else []
            if rows and rows[-1]["source_samples"][1] > 0:
                break
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    return {"run": run, "dg": dg, "recipe": recipe_file}


def test_collector_shards_come_from_the_trainers_checkpoints_and_are_consumed(trained):
    m = read_manifest(trained["dg"])
    assert m.kind == "dagger" and m.shards, (trained["run"] / "dagger.log").read_text()[-2000:]
    steps = {e.extra["checkpoint_step"] for e in m.shards}
    written = {int(p.name.split("-")[1]) for p in (trained["run"] / "checkpoints").glob("step-*")}
    assert steps and all(s % 10 == 0 and s <= max(written) for s in steps)
    for e in m.shards:
        for s in read_shard(trained["dg"] / "shards" / e.name, decode_images=False):
            assert s.episode["checkpoint_step"] == e.extra["checkpoint_step"]
            assert 0.0 <= s.episode["beta"] <= 1.0
    # The trainer took DAgger samples (source 1) once shards were listed.
    last = [r for r in read_metrics(trained["run"]) if "source_samples" in r][-1]
    assert last["source_samples"][1] > 0 and last["source_samples"][0] > 0
    assert validate(trained["dg"], workers=1)["ok"]
    # SIGTERM on the trainer stopped its collector too: no process still writes.
    n = len(read_manifest(trained["dg"]).shards)
    time.sleep(2)
    assert len(read_manifest(trained["dg"]).shards) == n


def test_killing_the_collector_loses_at_most_its_unfinished_shard(trained):
    dg, run = trained["dg"], trained["run"]
    before = {e.name: e.sha256 for e in read_manifest(dg).shards}
    cmd = [sys.executable, "-m", "cnstrain", "dagger", "--run", str(run), "--out", str(dg), "--recipe", str(trained["recipe"])]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 90
    while time.time() < deadline and len(read_manifest(dg).shards) < len(before) + 1:
        time.sleep(0.1)
    time.sleep(0.3)  # most likely in the middle of the next shard
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    after = read_manifest(dg)
    assert len(after.shards) > len(before)
    assert all(after.shard(n).sha256 == sha for n, sha in before.items())  # nothing lost or changed
    result = validate(dg, workers=1)
    assert result["ok"], result["problems"]
    # what the kill may leave: the shard it interrupted (.partial), or one finished and renamed
    # whose listing in dataset.json the kill pre-empted (a warning, never a problem)
    assert all(w["shard"].endswith(".partial") or "not listed in dataset.json" in w["message"]
               for w in result["warnings"]), result["warnings"]


def test_an_episode_ends_before_a_blank_current_image(trained, tmp_path, monkeypatch):
    """A camera that sees nothing (against a surface, past the scene) ends the episode: no
    blank image is stored, the episode's steps stay contiguous and validate passes."""
    import cnsdata.sim.sampling as sampling
    from cnsdata.dataset.dagger import load_dagger_recipe
    from cnstrain.dagger import collect

    real, seen = sampling.is_blank, []

    def blank_from_step_3(rgb, *a, **k):
        if sys._getframe(1).f_code.co_name == "episode":  # the collector's own check
            seen.append(1)
            return len(seen) > 3
        return real(rgb, *a, **k)

    monkeypatch.setattr(sampling, "is_blank", blank_from_step_3)
    recipe, settings = load_dagger_recipe(trained["recipe"])
    out = tmp_path / "dg"
    assert collect(trained["run"], out, recipe, settings, episodes=1, quiet=True) == 3
    samples = [s for e in read_manifest(out).shards for s in read_shard(out / "shards" / e.name, decode_images=False)]
    assert [s.episode["step"] for s in samples] == [0, 1, 2]
    result = validate(out, workers=1)
    assert result["ok"], result["problems"]


def test_a_policy_folder_rolls_out_as_the_run_it_was_exported_from(trained, tmp_path):
    """``--run`` may name an exported policy (a DAgger round on a finished policy): exported in
    fp32 from the run's last checkpoint, it draws the same episodes and writes the same samples
    as the run itself, with the card's training step as the checkpoint step."""
    import json

    import numpy as np

    from cnsdata.dataset.dagger import load_dagger_recipe
    from cnstrain.checkpoint import latest_checkpoint, step_of
    from cnstrain.dagger import collect, is_policy_folder

    policy = tmp_path / "policy"
    subprocess.run([sys.executable, "-m", "cnstrain", "export", str(trained["run"]), "--out", str(policy), "--fp32"],
                   check=True, capture_output=True)
    assert is_policy_folder(policy) and not is_policy_folder(trained["run"])
    step = step_of(latest_checkpoint(trained["run"]))
    assert json.loads((policy / "card.json").read_text())["step"] == step
    recipe, settings = load_dagger_recipe(trained["recipe"])

    def samples(source, out):
        n = collect(source, out, recipe, settings, episodes=1, quiet=True)
        got = [s for e in read_manifest(out).shards for s in read_shard(out / "shards" / e.name)]
        assert n == len(got) > 0
        return got

    from_run, from_policy = samples(trained["run"], tmp_path / "a"), samples(policy, tmp_path / "b")
    assert len(from_run) == len(from_policy)
    for a, b in zip(from_run, from_policy):
        assert b.episode["checkpoint_step"] == step == a.episode["checkpoint_step"]
        np.testing.assert_array_equal(a.current_image, b.current_image)
        np.testing.assert_array_equal(a.label, b.label)
        np.testing.assert_array_equal(a.T_world_cur, b.T_world_cur)
