"""cnstrain fit: bit-exact resumption after SIGKILL, checkpoint atomicity, recipe errors, AMP."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cnsdata.dataset.generate import generate
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.errors import ConfigError, UserError
from cnstrain.checkpoint import complete_checkpoints, latest_checkpoint
from cnstrain.recipe import load_train_recipe
from cnstrain.train import fit, lr_at, read_metrics

from netconfig import SMALL_NET  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY_P = ROOT / "recipes/train/tiny-P.toml"
# A network small enough for tests: 32 px images (2 x 2 patches).
SMALL = SMALL_NET


@pytest.fixture(scope="module")
def dataset(tiny32_dataset):
    return tiny32_dataset  # conftest.py: 32 px, 2 shards of 8 samples, 4 a scene


@pytest.fixture(scope="module")
def depth_dataset(tmp_path_factory):
    """The tiny dataset with 16-bit depth at every 2nd pixel: ground-truth matches."""
    d = tmp_path_factory.mktemp("data") / "tiny-depth"
    recipe = load_data_recipe(ROOT / "recipes/data/tiny.toml", {
        "output": {"num_shards": 2, "samples_per_shard": 8, "samples_per_scene": 4, "store_depth": True,
                   "depth_encoding": "16UC1", "depth_stride": 2},
        "camera": {"width": 32, "height": 32}})
    generate(recipe, d, progress=False)
    return d


def overrides(dataset, *extra):
    return SMALL + [f'data.sources=[{{path="{dataset}"}}]', *extra]


def cli(run_dir, sets):
    cmd = [sys.executable, "-m", "cnstrain", "fit", str(TINY_P), "--run-dir", str(run_dir), "--no-progress"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def final_state(run_dir):
    ckpt = latest_checkpoint(run_dir)
    return load_file(str(ckpt / "model.safetensors")), torch.load(ckpt / "optimizer.pt", weights_only=True)


def losses(run_dir):
    return [(r["step"], r["loss"], r["loss_norm"], r["loss_dir"]) for r in read_metrics(run_dir) if "loss" in r]


@pytest.mark.parametrize("workers, matching", [(0, False), (2, False), (2, True)])
def test_killed_and_resumed_run_matches_an_uninterrupted_one(dataset, depth_dataset, tmp_path, workers, matching):
    steps = 8
    sets = overrides(depth_dataset if matching else dataset, f"train.steps={steps}", "train.checkpoint_every=1",
                     f"data.workers={workers}",
                     *(["loss.matching=1.0", "train.teacher_matches_steps=5"] if matching else []))
    ref = tmp_path / "ref"
    subprocess.run(cli(ref, sets), check=True, capture_output=True)
    run = tmp_path / "run"
    proc = subprocess.Popen(cli(run, sets), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not any(len(complete_checkpoints(run)) and latest_checkpoint(run).name >= "step-00000003" for _ in [0]):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = int(latest_checkpoint(run).name.split("-")[1])
    assert 3 <= killed_at < steps
    subprocess.run(cli(run, sets), check=True, capture_output=True)
    assert losses(run) == losses(ref)
    assert [s for s, *_ in losses(run)] == list(range(1, steps + 1))  # no duplicated rows
    if matching:
        match_terms = [r["loss_match"] for r in read_metrics(run) if "loss" in r]
        assert match_terms == [r["loss_match"] for r in read_metrics(ref) if "loss" in r]
        assert all(m > 0 for m in match_terms)
    (w_run, o_run), (w_ref, o_ref) = final_state(run), final_state(ref)
    assert w_run.keys() == w_ref.keys() and all(torch.equal(w_run[k], w_ref[k]) for k in w_ref)
    for a, b in zip(o_run["state"].values(), o_ref["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in b)


def test_kill_during_checkpoint_writing_keeps_the_previous_one(dataset, tmp_path):
    run = tmp_path / "run"
    # A fresh process that dies (os._exit, no cleanup) in the middle of writing checkpoint 4.
    script = f"""
import os, sys, torch
import cnstrain.checkpoint as ck
from cnstrain.recipe import load_train_recipe
from cnstrain.train import fit
real = ck.atomic_write_bytes
def dying_write(path, data, *a, **k):
    if "step-00000004" in str(path) and str(path).endswith("optimizer.pt"):
        real(path, data, *a, **k)
        os._exit(9)
    return real(path, data, *a, **k)
ck.atomic_write_bytes = dying_write
r = load_train_recipe({str(TINY_P)!r}, {overrides(dataset, 'train.steps=6', 'train.checkpoint_every=2')!r})
fit(r, {str(run)!r}, progress=False)
"""
    p = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert p.returncode == 9
    assert latest_checkpoint(run).name == "step-00000002"
    assert list((run / "checkpoints").glob(".tmp-*"))  # the half-written one is there, uncounted
    # Resuming from it works and finishes the run.
    subprocess.run(cli(run, overrides(dataset, "train.steps=6", "train.checkpoint_every=2")), check=True, capture_output=True)
    assert latest_checkpoint(run).name == "step-00000006"
    assert not list((run / "checkpoints").glob(".tmp-*"))


@pytest.mark.parametrize("name", ["model.safetensors", "optimizer.pt", "trainer.json"])
def test_a_damaged_checkpoint_is_one_user_error_naming_it_and_its_file(dataset, tmp_path, name):
    run = tmp_path / "run"
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2"))
    fit(r, run, progress=False)
    bad = latest_checkpoint(run) / name
    bad.write_bytes(bad.read_bytes()[:40])  # cut short, as a copy that stopped part way
    with pytest.raises(UserError, match=f"step-00000002: checkpoint does not load: {name} "):
        fit(r, run, progress=False)


def test_a_different_recipe_is_refused(dataset, tmp_path):
    run = tmp_path / "run"
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2"))
    fit(r, run, progress=False)
    r2 = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2", "optim.lr=0.01", "model.width=64"))
    with pytest.raises(UserError, match="differing keys: model.width, optim.lr"):
        fit(r2, run, progress=False)


@pytest.mark.parametrize(
    "sets, words",
    [
        (["train.stpes=3"], ["unknown key 'train.stpes'"]),
        (["train.amp='fp8'"], ["'train.amp'", "one of"]),
        (["optim.lr=2.0"], ["optim.lr must be in (0, 1)"]),
        (["model.representation='Q'"], ["representation"]),
        (["data.sources=[]"], ["data.sources"]),
    ],
)
def test_recipe_errors_name_the_key_and_the_file(sets, words):
    with pytest.raises(ConfigError) as exc:
        load_train_recipe(TINY_P, sets)
    assert str(exc.value).startswith(str(TINY_P)) and all(w in str(exc.value) for w in words)


def test_extends_inherits_and_cli_error_is_one_line(tmp_path):
    r = load_train_recipe(ROOT / "recipes/train/tiny-S.toml")
    assert r.model.representation == "S" and r.model.width == load_train_recipe(TINY_P).model.width
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "nowhere.toml"\n')
    p = subprocess.run([sys.executable, "-m", "cnstrain", "fit", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "nowhere.toml" in p.stderr


def test_lr_schedule_is_warmup_then_cosine():
    r = load_train_recipe(TINY_P, ["train.steps=100", "schedule.warmup_steps=10", "schedule.min_lr_ratio=0.1"])
    lrs = [lr_at(s, r) for s in range(100)]
    assert lrs[0] == pytest.approx(r.optim.lr / 10) and lrs[9] == pytest.approx(r.optim.lr)
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    assert lr_at(100, r) == pytest.approx(0.1 * r.optim.lr)


def test_bf16_autocast_trains_on_the_cpu(dataset, tmp_path):
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=12", "train.amp='bf16'", "train.checkpoint_every=12", "optim.lr=0.003"))
    fit(r, tmp_path / "run", progress=False)
    rows = losses(tmp_path / "run")
    assert all(torch.isfinite(torch.tensor(x[1])) for x in rows)
    first, last = sum(x[1] for x in rows[:3]) / 3, sum(x[1] for x in rows[-3:]) / 3
    assert last < first  # it learns (the 8 training samples are easy to fit)


def test_fp16_needs_cuda(dataset, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.amp='fp16'"))
    with pytest.raises(UserError, match="fp16"):
        fit(r, tmp_path / "run", progress=False)


def test_two_process_ddp_equals_one_process_with_the_global_batch(dataset, tmp_path):
    # docs/training.md: R ranks with batch B read disjoint halves of each global batch of R*B
    # samples and average gradients, so they train like one process with batch R*B (equal up
    # to floating-point summation order).
    common = overrides(dataset, "train.steps=3", "train.checkpoint_every=3")
    one = tmp_path / "one"
    subprocess.run(cli(one, common + ["train.batch_size=8"]), check=True, capture_output=True)
    two = tmp_path / "two"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517", "-m", "cnstrain",
           "fit", str(TINY_P), "--run-dir", str(two), "--no-progress"]
    for s in common + ["train.batch_size=4"]:
        cmd += ["--set", s]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    (w1, _), (w2, _) = final_state(one), final_state(two)
    for k in w1:
        torch.testing.assert_close(w2[k], w1[k], atol=2e-5, rtol=1e-4)
    l1, l2 = losses(one), losses(two)
    assert [s for s, *_ in l2] == [1, 2, 3]  # rank 0 alone writes the log, once per step
    for a, b in zip(l1, l2):
        assert a[1] == pytest.approx(b[1], rel=1e-4)


def test_init_from_starts_from_the_given_weights_and_resumes_from_its_own(dataset, tmp_path):
    src = tmp_path / "src"
    fit(load_train_recipe(TINY_P, overrides(dataset, "train.steps=3", "train.checkpoint_every=3")), src, progress=False)
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=4", "train.checkpoint_every=2", f"train.init_from='{src}'"))
    run = tmp_path / "run"
    fit(r, run, progress=False)
    start = load_file(str(run / "checkpoints/step-00000000/model.safetensors"))
    w_src = load_file(str(latest_checkpoint(src) / "model.safetensors"))
    assert start.keys() == w_src.keys() and all(torch.equal(start[k], w_src[k]) for k in w_src)
    # A fresh initialisation from the same seed differs (the weights really came from src).
    fresh = tmp_path / "fresh"
    fit(load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2")), fresh, progress=False)
    assert not all(torch.equal(load_file(str(latest_checkpoint(fresh) / "model.safetensors"))[k], w_src[k]) for k in w_src)


def test_init_from_that_does_not_fit_is_one_user_error(dataset, tmp_path):
    src = tmp_path / "src"
    fit(load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=1")), src, progress=False)
    other = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "model.controller_width=16", f"train.init_from='{src}'"))
    with pytest.raises(UserError, match="init_from"):
        fit(other, tmp_path / "run", progress=False)
    missing = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", f"train.init_from='{tmp_path / 'nope'}'"))
    with pytest.raises(UserError, match="nope"):
        fit(missing, tmp_path / "run2", progress=False)


def test_wall_clock_budget_stops_early_with_a_checkpoint_and_stays_stopped(dataset, tmp_path):
    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=100000", "train.checkpoint_every=1000", "train.max_minutes=0.002"))
    run = tmp_path / "run"
    out = fit(r, run, progress=False)
    assert 1 <= out["step"] < 100000
    assert latest_checkpoint(run).name == f"step-{out['step']:08d}"
    assert losses(run)[-1][0] == out["step"]  # the last step is logged
    again = fit(r, run, progress=False)
    assert again["step"] == out["step"] and again.get("resumed")


def test_a_run_started_before_a_key_existed_resumes(dataset, tmp_path):
    import json

    r = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2"))
    run = tmp_path / "run"
    fit(r, run, progress=False)
    stored = json.loads((run / "recipe.json").read_text())
    del stored["train"]["max_minutes"], stored["train"]["init_from"]  # as an older version wrote it
    (run / "recipe.json").write_text(json.dumps(stored))
    assert fit(r, run, progress=False)["resumed"]  # same recipe: nothing to do, no refusal
    other = load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2", "train.max_minutes=5"))
    with pytest.raises(UserError, match="train.max_minutes"):
        fit(other, run, progress=False)


def test_cnstrain_val_gives_the_val_loss_fit_logged(dataset, tmp_path):
    import json

    sets = overrides(dataset, "train.steps=4", "train.checkpoint_every=4", "train.val_every=4", "train.val_batches=2")
    run = tmp_path / "run"
    fit(load_train_recipe(TINY_P, sets), run, progress=False)
    logged = [r for r in read_metrics(run) if "val_loss" in r][-1]
    cmd = [sys.executable, "-m", "cnstrain", "val", str(TINY_P), str(run), "--json"]
    for s in sets:
        cmd += ["--set", s]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    row = json.loads(out.strip().splitlines()[-1])
    assert row["weights"].endswith("step-00000004/model.safetensors")
    for k in ("val_loss", "val_loss_norm", "val_loss_dir"):
        assert abs(row[k] - logged[k]) < 1e-6
    bad = subprocess.run(cmd[:5] + [str(tmp_path / "nope")] + cmd[6:], capture_output=True, text=True)
    assert bad.returncode != 0 and str(tmp_path / "nope") in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_arrival_table_against_a_direct_computation(dataset, tmp_path):
    """cnstrain val --arrival: precision / recall of "predicted speed below t" against the
    labels' success tolerance, recomputed here from the model's outputs on the same batches."""
    import numpy as np

    from cnstrain.model import load_model
    from cnstrain.train import Streams
    from cnstrain.val import ARRIVE_GRID, arrival_table

    sets = overrides(dataset, "train.steps=2", "train.checkpoint_every=2", "train.val_batches=2")
    run = tmp_path / "run"
    recipe = load_train_recipe(TINY_P, sets)
    fit(recipe, run, progress=False)
    model = load_model(latest_checkpoint(run) / "model.safetensors")
    got = arrival_table(model, recipe, translation=0.5, rotation_deg=30.0)
    s, v = [], []
    with torch.no_grad():
        for i, b in enumerate(Streams(recipe, 0, 1).val_iter()):
            if i >= 2:
                break
            s.append(model(b["current"], b["desired"]).velocity().norm(dim=-1).numpy())
            v.append(b["label"].numpy())
    s, v = np.concatenate(s), np.concatenate(v)
    inside = (np.linalg.norm(v[:, :3], axis=1) < 0.5) & (np.linalg.norm(v[:, 3:], axis=1) < np.deg2rad(30))
    assert got["pairs"] == len(s) and got["inside"] == pytest.approx(inside.mean())
    for row, tau in zip(got["thresholds"], ARRIVE_GRID):
        below = s < tau
        assert row["below"] == pytest.approx(below.mean())
        if below.any():
            assert row["precision"] == pytest.approx(inside[below].mean())
    ok = [r["arrive"] for r in got["thresholds"] if r["below"] > 0 and r["precision"] >= 0.95]
    assert got["suggested"] == (max(ok) if ok else 0.0)


def test_constant_baseline_against_a_direct_computation(dataset):
    import numpy as np

    from cnsdata.dataset.shards import read_shard
    from cnstrain.val import constant_baseline

    recipe = load_train_recipe(TINY_P, overrides(dataset, "train.val_batches=1"))
    got = constant_baseline(recipe)
    samples = [s for p in sorted((dataset / "shards").glob("*.mcap")) for s in read_shard(p, decode_images=False)]
    train = np.array([s.label for s in samples if s.split == "train"])
    unit = train / np.linalg.norm(train, axis=1, keepdims=True)
    mean = unit.sum(axis=0) / np.linalg.norm(unit.sum(axis=0))
    np.testing.assert_allclose(got["direction"], mean, atol=1e-9)
    val = np.array([s.label for s in samples if s.split == "val"])[: recipe.train.batch_size]
    want = np.mean(1.0 - val @ mean / np.linalg.norm(val, axis=1))
    assert abs(got["val_loss_dir"] - want) < 1e-6


def test_validation_reports_match_accuracy_with_depth(dataset, depth_dataset, tmp_path):
    sets = overrides(depth_dataset, "train.steps=2", "train.checkpoint_every=2", "train.val_every=2",
                     "train.val_batches=2", "data.matches=true")
    run = tmp_path / "run"
    fit(load_train_recipe(TINY_P, sets), run, progress=False)
    val = [r for r in read_metrics(run) if "val_loss" in r][-1]
    assert 0.0 <= val["val_match_acc"] <= 1.0 and val["val_loss_match"] > 0
    no_depth = tmp_path / "no-depth"
    with pytest.raises(UserError, match="store_depth"):
        fit(load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "loss.matching=1.0")), no_depth, progress=False)


def test_export_writes_a_loadable_half_size_policy_with_its_card(dataset, tmp_path):
    import json

    from cnstrain.export import export_policy
    from cnstrain.model import load_model

    sets = overrides(dataset, "train.steps=2", "train.checkpoint_every=2", "train.val_every=2", "train.val_batches=1")
    run = tmp_path / "run"
    fit(load_train_recipe(TINY_P, sets), run, progress=False)
    out = export_policy(run, tmp_path / "policy")
    card = json.loads((out / "card.json").read_text())
    assert card["step"] == 2 and card["weights_dtype"] == "float16" and card["validation"]["step"] == 2
    assert card["data"][0]["recipe_hash"] == json.loads((dataset / "dataset.json").read_text())["recipe_hash"]
    full, half = load_model(latest_checkpoint(run) / "model.safetensors"), load_model(out / "model.safetensors")
    assert (out / "model.safetensors").stat().st_size < 0.6 * (latest_checkpoint(run) / "model.safetensors").stat().st_size
    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        a, b = full(img, img.flip(-1)).velocity(), half(img, img.flip(-1)).velocity()
    assert torch.allclose(a, b, rtol=2e-2, atol=2e-3)
    with pytest.raises(UserError, match="results.json"):
        export_policy(run, tmp_path / "p2", results=[str(tmp_path)])
    # The arrival threshold travels with the policy: its card holds it, the policy reads it
    # unless told otherwise; a policy without one has none.
    from cnstrain.policy import NeuralPolicy

    with_arrive = export_policy(run, tmp_path / "p3", arrive=0.05)
    assert json.loads((with_arrive / "card.json").read_text())["arrive"] == 0.05
    assert NeuralPolicy.from_checkpoint(with_arrive).arrive == 0.05
    assert NeuralPolicy.from_checkpoint(with_arrive, arrive=0.0).arrive == 0.0
    assert "arrive" not in card and NeuralPolicy.from_checkpoint(out).arrive == 0.0
    # So does the loop's Kalman smoothing (cnstrain eval applies it, tests/evaluate); and the
    # export reproduces: the same run gives the same weights file, byte for byte.
    from cnstrain.policy import card_settings

    with_kalman = export_policy(run, tmp_path / "p4", kalman=(1.0, 1e-3))
    assert json.loads((with_kalman / "card.json").read_text())["kalman"] == {"q": 1.0, "r": 1e-3}
    assert card_settings(with_kalman / "model.safetensors").kalman == (1.0, 1e-3) and "kalman" not in card
    assert (with_kalman / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    # Settings of how the network runs can change at export; the weights stay; others are refused.
    searched = export_policy(run, tmp_path / "p5", model_settings=["rotation_search=true"])
    turned = load_model(searched / "model.safetensors")
    assert turned.config.rotation_search and not half.config.rotation_search
    assert all(torch.equal(a, b) for a, b in zip(turned.state_dict().values(), half.state_dict().values()))
    assert json.loads((searched / "card.json").read_text())["model_settings"] == ["rotation_search=true"]
    for bad, message in (("refine=true", "changes the network's weights"), ("no_such_key=1", "not a model config key"),
                         ("rotation_search=3", "rotation_search must be true or false")):
        with pytest.raises(UserError, match=message):
            export_policy(run, tmp_path / "p6", model_settings=[bad])
    assert not (tmp_path / "p6").exists()
    # An exported policy exported again keeps its provenance; with new settings its validation
    # (measured as it ran before) is dropped, and the weights stay byte for byte.
    again = export_policy(out, tmp_path / "p7")
    c7 = json.loads((again / "card.json").read_text())
    assert c7["derived_from"] == str(out) and c7["step"] == 2 and c7["source_run"] == str(run)
    assert c7["validation"] == card["validation"] and c7["data"] == card["data"]
    assert (again / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    resettled = export_policy(searched, tmp_path / "p8", kalman=(1.0, 1e-3))
    c8 = json.loads((resettled / "card.json").read_text())
    assert c8["model_settings"] == ["rotation_search=true"] and c8["kalman"]["q"] == 1.0 and c8["validation"]
    changed = export_policy(out, tmp_path / "p9", model_settings=["rotation_search=true"])
    c9 = json.loads((changed / "card.json").read_text())
    assert c9["validation"] is None and c9["model_settings"] == ["rotation_search=true"] and c9["step"] == 2
    # A setting turned back replaces its earlier value, and the weights come back byte for byte.
    back = export_policy(changed, tmp_path / "p10", model_settings=["rotation_search=false"])
    assert json.loads((back / "card.json").read_text())["model_settings"] == ["rotation_search=false"]
    assert (back / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    (tmp_path / "p3" / "card.json").write_text("{not json")
    with pytest.raises(UserError, match="card.json"):
        NeuralPolicy.from_checkpoint(with_arrive)


def test_export_writes_the_model_card_from_the_card(dataset, tmp_path, monkeypatch):
    import json

    from cnstrain.evaluate import evaluate_policy
    from cnstrain.evaluate.bench import BenchCamera, BenchRecipe, build_benchmark
    from cnstrain.export import export_policy
    from cnstrain.model_card import model_card

    run = tmp_path / "run"
    fit(load_train_recipe(TINY_P, overrides(dataset, "train.steps=2", "train.checkpoint_every=2")), run, progress=False)
    bench = build_benchmark(BenchRecipe(name="t-card", seed=3, episodes=2, camera=BenchCamera(32, 32)))
    evaluate_policy("pbvs-oracle", bench, tmp_path / "mine", workers=1, plots=False, label="as-if-mine")
    evaluate_policy("pbvs-oracle", bench, tmp_path / "base", workers=1, plots=False)
    mine = json.loads((tmp_path / "mine/results.json").read_text())["summary"]
    monkeypatch.chdir(ROOT)  # the chain recipe's paths are as typed at the repository root
    out = export_policy(run, tmp_path / "policy", results=[str(tmp_path / "mine")], baselines=[str(tmp_path / "base")],
                        kalman=(1.0, 1e-3), about="A policy for this test.", limits=["Fails everywhere.", "Slow."],
                        chain="recipes/chains/tiny.toml")
    readme = (out / "README.md").read_text()
    te, re = mine["te_mm"]["success"]["mean"], mine["re_deg"]["success"]["mean"]
    cell = f"{mine['successes']}/2, {te:.2f} mm, {re:.2f} deg; {mine['below_ground']} below"  # the oracle never dives
    assert mine["below_ground"] == 0 and f"| `t-card` | {cell} | {cell} |" in readme
    assert '"below": the episodes that ended with the camera below the ground plane' in readme
    assert "| set | this policy | pbvs-oracle |" in readme
    assert "A policy for this test." in readme and "- Fails everywhere.\n- Slow." in readme
    assert "`cnstrain chain recipes/chains/tiny.toml`" in readme and "- `recipes/train/tiny-P-round2.toml`" in readme
    assert "Kalman smoothing of its command (q 1, r 0.001)" in readme and "No pretrained part" in readme
    card = json.loads((out / "card.json").read_text())
    assert readme == model_card(card, json.loads((out / "recipe.json").read_text()), str(out))
    # Exported again in place: the card's rows and text carry over and the model card comes out the same.
    export_policy(out, out, kalman=(1.0, 1e-3))
    assert (out / "README.md").read_text() == readme
    assert json.loads((out / "card.json").read_text())["closed_loop"] == card["closed_loop"]
    # With new settings of how it runs, what was measured of it no longer holds.
    searched = export_policy(out, tmp_path / "searched", model_settings=["rotation_search=true"])
    assert "Not evaluated in closed loop yet" in (searched / "README.md").read_text()
    # So with another setting of how it acts: an adaptive gain (the network's validation still holds).
    gained = export_policy(out, tmp_path / "gained", kalman=(1.0, 1e-3), adaptive_gain=(3.0, 0.2))
    gained_card = json.loads((gained / "card.json").read_text())
    assert gained_card["adaptive_gain"] == {"at_zero": 3.0, "knee": 0.2, "confidence": 0.0} and gained_card["closed_loop"] == []
    assert gained_card["validation"] == card["validation"]
    assert "Not evaluated in closed loop yet" in (gained / "README.md").read_text()
    assert "an adaptive gain on its command, x3 near the goal" in (gained / "README.md").read_text()
    assert "adaptive_gain" not in json.loads((export_policy(gained, tmp_path / "ungained", kalman=(1.0, 1e-3),
                                                            adaptive_gain=(1.0, 0.2)) / "card.json").read_text())
    from cnstrain.cli import main

    assert main(["export", str(out), "--out", str(tmp_path / "bad"), "--adaptive-gain", "3", "0"]) == 2
    assert not (tmp_path / "bad").exists()
    pretrained = model_card(card, {"model": {"pretrained_backbone": "w/vit.safetensors", "pretrained_kind": "timm-vit-b16"}},
                            "p")
    assert "`w/vit.safetensors`" in pretrained and "licence of that file's source" in pretrained


def test_match_oracle_table_against_a_direct_computation(depth_dataset, tmp_path):
    """cnstrain val --match-oracle: the trained controller's direction term on the network's own
    refined matches equals the validation's, and on the exact matches (where seen) what the
    controller gives them directly; the class shares are shares. A model without a refiner is
    refused."""
    import numpy as np
    import torch.nn.functional as F

    from cnstrain.model import CNSNet, ModelConfig
    from cnstrain.train import Streams
    from cnstrain.val import match_oracle_table

    sets = overrides(depth_dataset, "train.val_batches=2", "data.matches=true", "model.refine=true",
                     'model.controller_head="error"', "model.refine_crop=16", "model.refine_width=8")
    recipe = load_train_recipe(TINY_P, sets)
    torch.manual_seed(0)
    model = CNSNet(recipe.model).eval()
    torch.nn.init.normal_(model.refiner.net[-1].weight, std=0.3)
    got = match_oracle_table(model, recipe)
    own, exact = [], []
    with torch.no_grad():
        for i, b in enumerate(Streams(recipe, 0, 1).val_iter()):
            if i >= 2:
                break
            out = model(b["current"], b["desired"], b["match_xy"])
            cos = F.cosine_similarity(out.direction, b["label"].float(), dim=-1)
            own.append((1 - cos).numpy())
            seen = torch.isfinite(b["match_xy"]).all(-1, keepdim=True)
            xy = torch.where(seen, torch.nan_to_num(b["match_xy"]), out.refined_xy)
            _, d = model.control(b["current"], b["desired"], xy, torch.sigmoid(out.visibility_logit))
            exact.append((1 - F.cosine_similarity(d, b["label"].float(), dim=-1)).numpy())
    assert got["pairs"] == len(np.concatenate(own))
    assert got["direction"]["own"] == pytest.approx(np.concatenate(own).mean(), abs=1e-5)
    assert got["direction"]["every seen match exact"] == pytest.approx(np.concatenate(exact).mean(), abs=1e-5)
    for key in ("out_of_reach_share_of_seen", "tail_share_of_in_reach", "mean_weight_unseen"):
        assert 0.0 <= got[key] <= 1.0
    with pytest.raises(UserError, match="model.refine"):
        match_oracle_table(CNSNet(ModelConfig(**{**recipe.model.to_dict(), "refine": False})), recipe)


def test_binned_table_partitions_the_validation_pairs(depth_dataset):
    """cnstrain val --bins: every val pair falls in one in-plane rotation bin and one tilt bin;
    the pooled match accuracy and the mean direction term over the bins are the validation's
    (val_match_acc, val_loss_dir)."""
    import numpy as np

    from cnstrain.model import CNSNet
    from cnstrain.train import Streams, validation_loss
    from cnstrain.val import binned_table

    recipe = load_train_recipe(TINY_P, overrides(depth_dataset, "train.val_batches=2", "data.matches=true"))
    torch.manual_seed(0)
    model = CNSNet(recipe.model).eval()
    got = binned_table(model, recipe)
    ref = validation_loss(model, Streams(recipe, 0, 1).val_iter, recipe, torch.device("cpu"))
    for key in ("roll", "tilt"):
        rows = [r for r in got[key] if r["pairs"]]
        assert sum(r["pairs"] for r in got[key]) == got["pairs"] > 0
        n = np.array([r["pairs"] for r in rows])
        assert float((np.array([r["dir"] for r in rows]) * n).sum() / n.sum()) == pytest.approx(ref["val_loss_dir"], abs=1e-5)
    # pooled accuracy: weights are seen patches per bin, so check the one-bin-wide table instead
    import cnstrain.val as val

    old = val.ROLL_BINS_DEG
    try:
        val.ROLL_BINS_DEG = (0.0, 180.0)
        one = binned_table(model, recipe)["roll"][0]
    finally:
        val.ROLL_BINS_DEG = old
    assert one["pairs"] == got["pairs"] and one["match_acc"] == pytest.approx(ref["val_match_acc"], abs=1e-9)



def test_binned_table_groups_the_validation_pairs_by_their_scenes(depth_dataset):
    """cnstrain val --bins by scene: the pairs grouped by ground texture and by objects are the
    val samples of the shards, counted from the scene specs the shards carry (read here by
    cnsdata's own shard reader); each pair once in each grouping."""
    from collections import Counter

    from cnsdata.dataset.shards import read_shard, read_shard_info
    from cnstrain.model import CNSNet
    from cnstrain.val import binned_table

    recipe = load_train_recipe(TINY_P, overrides(depth_dataset, "train.val_batches=1000", "data.matches=true"))
    torch.manual_seed(0)
    got = binned_table(CNSNet(recipe.model).eval(), recipe)
    grounds, objects = Counter(), Counter()
    for shard in sorted((depth_dataset / "shards").glob("*.mcap")):
        specs = read_shard_info(shard).scenes
        for sample in read_shard(shard, decode_images=False):
            if sample.split == "val":
                spec = specs[sample.scene_id]
                tex = spec["ground"]["texture"]
                grounds["flat" if tex is None else tex["pattern"] if tex["kind"] == "procedural" else "image"] += 1
                n = len(spec["objects"])
                objects["1" if n == 1 else "2-3" if n <= 3 else "4+"] += 1
    assert got["pairs"] == sum(grounds.values()) > 0
    assert {r["name"]: r["pairs"] for r in got["ground"]} == dict(grounds)
    assert {r["name"]: r["pairs"] for r in got["objects"] if r["pairs"]} == dict(objects)


def test_derotate_trains_and_validates_on_the_rolled_pairs(depth_dataset, tmp_path):
    """train.derotate: every batch the network sees (training and validation) is the batch with
    each desired camera rolled by its pair's quarter turn (turn_desired of turns_from_labels),
    so the validation of a derotating recipe is that of the plain recipe on the rolled batches."""
    from cnstrain.model import CNSNet
    from cnstrain.model.align import turn_desired, turns_from_labels
    from cnstrain.train import Streams, validation_loss
    from cnstrain.train.validation import recipe_view

    base = overrides(depth_dataset, "train.val_batches=2", "data.matches=true", "loss.matching=1.0")
    plain = load_train_recipe(TINY_P, base)
    rolled = load_train_recipe(TINY_P, base + ["train.derotate=true"])
    torch.manual_seed(0)
    model = CNSNet(plain.model).eval()
    got = validation_loss(model, Streams(rolled, 0, 1).val_iter, rolled, torch.device("cpu"))

    def turned_iter():
        for b in Streams(plain, 0, 1).val_iter():
            grid = (plain.model.image_size // plain.model.patch,) * 2
            yield turn_desired(b, turns_from_labels(b["label"]), grid)

    want = validation_loss(model, turned_iter, plain, torch.device("cpu"))
    assert got["val_loss_dir"] == pytest.approx(want["val_loss_dir"], abs=1e-6)
    assert got["val_match_acc"] == pytest.approx(want["val_match_acc"], abs=1e-9)
    b = next(Streams(plain, 0, 1).val_iter())
    assert recipe_view(b, plain) is b
    with pytest.raises(UserError, match="derotate"):
        load_train_recipe(TINY_P, base + ["train.derotate=3"])
    sets = overrides(depth_dataset, "train.steps=2", "train.derotate=true", "loss.matching=1.0", "train.val_every=2")
    subprocess.run(cli(tmp_path / "run", sets), check=True, capture_output=True)
