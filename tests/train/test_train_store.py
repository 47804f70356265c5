"""Training on a dataset in an object store (a real S3-compatible server): a fit with its data
and its checkpoints there, killed and resumed on another run directory, matches bit for bit an
uninterrupted fit on the local copy; ``cnstrain dagger`` appends to a live DAgger dataset in the
store that a stream picks up at its epoch boundaries."""

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from cnsdata.dataset.manifest import read_manifest
from cnsdata.dataset.validate import validate
from cnstrain.checkpoint import complete_checkpoints
from cnstrain.data import LoaderConfig, ShardStream

from netconfig import SMALL_NET  # noqa: E402
from s3server import upload_dataset  # noqa: E402
from test_train import cli, final_state, losses, overrides  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY_P = ROOT / "recipes/train/tiny-P.toml"

pytestmark = pytest.mark.store


def test_fit_killed_and_resumed_elsewhere_from_the_store_matches_a_local_fit(s3, tiny32_dataset, tmp_path):
    """Data and checkpoints in the store: a fit killed mid-run resumes in an empty run
    directory (another machine) from the store's latest checkpoint, and ends bit for bit where
    an uninterrupted fit on the local copy of the data ends."""
    from cnsdata.storage import open_root
    from cnstrain.checkpoint import store_checkpoints

    url = upload_dataset(tiny32_dataset, s3.url("fit"))
    ckpts = s3.url("fit-run")
    steps = 6
    common = ["train.steps=6", "train.checkpoint_every=1"]
    env = {**os.environ, "CNSDATA_CACHE": str(tmp_path / "cache")}
    ref = tmp_path / "ref"  # the uninterrupted fit on the local copy, run beside the killed one
    reference = subprocess.Popen(cli(ref, overrides(tiny32_dataset, *common)), stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL, env=env)
    run = tmp_path / "run"
    sets = overrides(url, *common, f'train.checkpoint_store="{ckpts}"')
    proc = subprocess.Popen(cli(run, sets), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    store = open_root(ckpts)
    deadline = time.time() + 120
    while time.time() < deadline and not (store_checkpoints(store) and store_checkpoints(store)[-1] >= "step-00000003"):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert reference.wait(120) == 0
    killed_at = int(store_checkpoints(store)[-1].split("-")[1])
    assert 3 <= killed_at < steps
    elsewhere = tmp_path / "elsewhere"  # no run directory: everything comes from the store
    out = subprocess.run(cli(elsewhere, sets), check=True, capture_output=True, text=True, env=env)
    assert f"resuming {elsewhere} from step {killed_at}" in out.stdout
    assert losses(elsewhere) == [row for row in losses(ref) if row[0] > killed_at]
    assert [row for row in losses(run) if row[0] <= killed_at] == [row for row in losses(ref) if row[0] <= killed_at]
    (w_run, o_run), (w_ref, o_ref) = final_state(elsewhere), final_state(ref)
    assert w_run.keys() == w_ref.keys() and all(torch.equal(w_run[k], w_ref[k]) for k in w_ref)
    for a, b in zip(o_run["state"].values(), o_ref["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in b)
    assert store_checkpoints(store) == [p.name for p in complete_checkpoints(elsewhere)][-3:]  # pruned alike
    assert store_checkpoints(store)[-1] == f"step-{steps:08d}"


@pytest.fixture
def policy_run(tmp_path):
    """A run directory holding one complete checkpoint of the test network (untrained: the
    collector only needs a policy to act)."""
    from cnstrain.checkpoint import save_checkpoint
    from cnstrain.model import CNSNet
    from cnstrain.recipe import load_train_recipe

    recipe = load_train_recipe(TINY_P, SMALL_NET)
    torch.manual_seed(0)
    model = CNSNet(recipe.model)
    run = tmp_path / "run"
    save_checkpoint(run, 0, model, torch.optim.AdamW(model.parameters()), None, {"step": 0})
    return run


def test_cnstrain_dagger_appends_to_a_live_store_dataset(s3, policy_run, tmp_path):
    from cnstrain.cli import main

    recipe = tmp_path / "dagger.toml"
    recipe.write_text((ROOT / "recipes/data/tiny-dagger.toml").read_text()
                      .replace("width = 64", "width = 32").replace("height = 64", "height = 32")
                      .replace("max_steps = 40", "max_steps = 4").replace("episodes_per_shard = 2", "episodes_per_shard = 1"))
    url = s3.url("dagger")
    threads = torch.get_num_threads()  # the collector pins torch to one thread in its process
    cmd = ["dagger", "--run", str(policy_run), "--out", url, "--recipe", str(recipe),
           "--storage-option", f"endpoint_url={s3.endpoint}"]
    try:
        assert main(cmd + ["--episodes", "1"]) == 0
        stream = ShardStream(LoaderConfig((url,), batch_size=2, seed=0, cache_dir=str(tmp_path / "cache")), None)
        first = [r.name for r in stream.snapshot.shards[0]]
        assert first == ["dagger-w00-000000.mcap"]
        assert main(cmd + ["--episodes", "2"]) == 0  # the worker resumes after its shard: one more
    finally:
        torch.set_num_threads(threads)
    m = read_manifest(url)
    assert [e.name for e in m.shards] == ["dagger-w00-000000.mcap", "dagger-w00-000001.mcap"] and m.kind == "dagger"
    assert [r.name for r in stream.snapshot.shards[0]] == first  # the epoch in flight keeps its shards
    stream.next_epoch()
    assert [r.name for r in stream.snapshot.shards[0]] == [e.name for e in m.shards]
    result = validate(url, workers=1)
    assert result["ok"] and result["samples_checked"] == m.num_samples > 0, result
