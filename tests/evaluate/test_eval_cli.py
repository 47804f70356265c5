"""``cnstrain eval`` end to end: outputs and their keys, 1 vs 2 workers give the same records,
user errors are one line and exit 2, POLICY paths resolve to the latest complete checkpoint,
and a (tiny, untrained) neural policy runs through the same loop."""

import json
from pathlib import Path

import pytest
import torch

from cnsdata.errors import UserError
from cnstrain.cli import main
from cnstrain.evaluate import evaluate_policy
from cnstrain.evaluate.bench import BenchCamera, BenchRecipe, LoopConfig, build_benchmark, write_manifest
from cnstrain.evaluate.policies import resolve_model_path

ROOT = Path(__file__).resolve().parents[2]
TIMING = {"act_seconds"}


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    bench = build_benchmark(BenchRecipe(name="t-cli", seed=7, episodes=2, camera=BenchCamera(64, 64)))
    return write_manifest(bench, tmp_path_factory.mktemp("m") / "t-cli.json")


def _records(res):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in res["episodes"]]


def test_eval_writes_results_and_is_independent_of_workers(manifest, tmp_path, capsys):
    out = tmp_path / "oracle"
    assert main(["eval", "--policy", "pbvs-oracle", "--bench", str(manifest), "--out", str(out),
                 "--workers", "1", "--no-progress"]) == 0
    assert "SR 2/2" in capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    for key in ("success_rate", "success_rate_ci95", "te_mm", "re_deg", "steps", "fps"):
        assert key in res["summary"]
    assert res["summary"]["success_rate"] == 1.0 and len(res["episodes"]) == 2
    for name in ("results.md", "trajectories-3d.png", "errors.png", "trajectories.npz"):
        assert (out / name).stat().st_size > 0
    assert "| pbvs-oracle | 2/2" in (out / "results.md").read_text()
    # the oracle is the expert: as fast as it on every step, and results.md says so
    assert res["summary"]["speed_ratio"] == {"median": pytest.approx(1.0), "episodes": 2}
    assert "cosine >= 0.9): median 1.00 over 2 episodes" in (out / "results.md").read_text()
    two = evaluate_policy("pbvs-oracle", manifest, None, workers=2)
    assert _records(two) == _records(res)
    short = evaluate_policy("pbvs-oracle", manifest, None, workers=1, episodes=1, max_steps=5)
    assert short["loop"]["max_steps"] == 5 and short["episodes"][0]["stop_reason"] == "max_steps"
    assert main(["eval", "--table", str(out)]) == 0
    assert "| pbvs-oracle | t-cli | 2/2" in capsys.readouterr().out
    # By set: a column for every committed benchmark set (and this one), 'not run' where none.
    assert main(["eval", "--table", str(out), "--by-set"]) == 0
    head, _, row = capsys.readouterr().out.splitlines()
    committed = sorted(p.stem.removeprefix("sim-v1-") for p in (ROOT / "manifests/benchmarks").glob("*.json"))
    assert head == "| policy | " + " | ".join(f"`{c}`" for c in committed + ["t-cli"]) + " |"
    te, re = res["summary"]["te_mm"]["success"]["mean"], res["summary"]["re_deg"]["success"]["mean"]
    assert row == "| pbvs-oracle | " + "not run | " * len(committed) + f"2/2, {te:.2f}, {re:.2f} |"
    # By scene: the episodes' grounds and object counts as the manifest's own scenes give them.
    scenes = [json.loads(manifest.read_text())["episodes"][r["index"]]["scene"] for r in res["episodes"]]
    assert [(r["ground"], r["objects"]) for r in res["episodes"]] == [
        ("flat" if (t := sc["ground"]["texture"]) is None else t["pattern"] if t["kind"] == "procedural" else "image",
         len(sc["objects"])) for sc in scenes]
    assert main(["eval", "--table", str(out), "--by-scene"]) == 0
    by_scene = capsys.readouterr().out
    assert by_scene.splitlines()[2].startswith("| pbvs-oracle | 2 | ")
    cells = by_scene.splitlines()[2].removesuffix(" |").split(" | ")[2:]  # each episode once by ground, once by objects
    assert sum(int(c.split("/")[1]) for c in cells if c != "-") == 2 * 2
    # results written before the traits were recorded read them from the manifest they name ...
    old = tmp_path / "old"
    old.mkdir()
    stripped = dict(res, episodes=[{k: v for k, v in r.items() if k not in ("ground", "objects")} for r in res["episodes"]])
    (old / "results.json").write_text(json.dumps(stripped))
    assert main(["eval", "--table", str(old), "--by-scene"]) == 0
    assert capsys.readouterr().out == by_scene
    # ... and say so in one line where it is not there
    (old / "results.json").write_text(json.dumps(dict(stripped, bench=dict(res["bench"], source="gone/t-elsewhere.json"))))
    assert main(["eval", "--table", str(old), "--by-scene"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no scene traits" in err and "results.json" in err and "\n" not in err
    assert main(["eval", "--table", str(out), "--by-scene", "--by-set"]) == 2
    assert "give one" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--policy", "no-such-policy", "--bench", "{m}", "--out", "{o}"], "not a policy name"),
    (["--policy", "pbvs-oracle", "--out", "{o}"], "--bench is required"),
    (["--policy", "pbvs-oracle", "--bench", "missing.json", "--out", "{o}"], "missing.json: no such benchmark manifest"),
    (["--policy", "pbvs-oracle", "--bench", "{m}", "--out", "{o}", "--episodes", "0"], "--episodes must be at least 1"),
    (["--table", "{o}"], "no results.json"),
    (["--policy", "pbvs-oracle", "--bench", "{m}", "--out", "{o}", "--max-steps", "0"], "--max-steps must be at least 1"),
])
def test_user_errors_are_one_line(manifest, tmp_path, capsys, argv, message):
    argv = [a.format(m=manifest, o=tmp_path / "x") for a in argv]
    assert main(["eval", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


def _tiny_model():
    from cnstrain.model import CNSNet, ModelConfig

    torch.manual_seed(0)
    return CNSNet(ModelConfig(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"),
                              anchors=4, fine_width=8, controller_width=32, controller_depth=1)).eval()


def test_policy_paths_resolve_to_the_latest_complete_checkpoint(tmp_path):
    from cnstrain.model import save_model

    run = tmp_path / "run"
    with pytest.raises(UserError, match="no complete checkpoint"):
        (run / "checkpoints").mkdir(parents=True)
        resolve_model_path(str(run))
    model = _tiny_model()
    for step, complete in ((300, True), (400, False), (200, True)):
        d = run / "checkpoints" / f"step-{step:08d}"
        d.mkdir()
        save_model(model, d / "model.safetensors")
        if complete:
            (d / "COMPLETE").write_text(f"{step}\n")
    want = run / "checkpoints" / "step-00000300" / "model.safetensors"
    assert resolve_model_path(str(run)) == want
    assert resolve_model_path(str(want.parent)) == want
    assert resolve_model_path(str(want)) == want

    # The neural policy through the same loop (untrained: only that it runs and is recorded).
    bench = build_benchmark(BenchRecipe(name="t-nn", seed=7, episodes=1, camera=BenchCamera(64, 64),
                                        loop=LoopConfig(max_steps=4, stop_patience=1)))
    res = evaluate_policy(str(run), bench, tmp_path / "nn", workers=1, hybrid=False, plots=False)
    assert res["label"] == "cnsv2 run/step-00000300 (PBVS only)"
    assert 1 <= res["episodes"][0]["steps"] <= 4 and res["summary"]["fps"] > 0


def test_an_exported_policys_card_settings_apply_unless_overridden(tmp_path, capsys):
    """A card's ``kalman`` (q, r) and ``arrive`` are how the policy runs by default; an explicit
    option wins (``kalman=False`` / ``--no-kalman``); a broken card is one line naming it."""
    from cnstrain.model import save_model
    from cnstrain.policy import CardSettings, card_settings

    d = tmp_path / "policy"
    save_model(_tiny_model(), d / "model.safetensors")
    assert card_settings(d / "model.safetensors") == CardSettings()  # no card: nothing applied
    (d / "card.json").write_text(json.dumps({"kalman": {"q": 2.0, "r": 0.01}, "arrive": 0.5}))
    assert card_settings(d / "model.safetensors") == CardSettings(0.5, (2.0, 0.01))
    bench = build_benchmark(BenchRecipe(name="t-card", seed=7, episodes=1, camera=BenchCamera(64, 64),
                                        loop=LoopConfig(max_steps=3, stop_patience=1)))
    on = evaluate_policy(str(d), bench, None, workers=1, plots=False)
    assert on["label"] == "cnsv2 policy (Kalman, arrive 0.5)"
    assert on["options"]["kalman"] and (on["options"]["kalman_q"], on["options"]["kalman_r"]) == (2.0, 0.01)
    off = evaluate_policy(str(d), bench, None, workers=1, plots=False, kalman=False, arrive=0.0)
    assert off["label"] == "cnsv2 policy" and not off["options"]["kalman"]
    mine = evaluate_policy(str(d), bench, None, workers=1, plots=False, kalman_r=0.5)
    assert (mine["options"]["kalman_q"], mine["options"]["kalman_r"]) == (2.0, 0.5)
    (d / "card.json").write_text(json.dumps({"kalman": {"q": 2.0, "r": 0.01}, "unsure": {"confidence": 0.2, "steps": 7}}))
    assert card_settings(d / "model.safetensors") == CardSettings(0.0, (2.0, 0.01), (0.2, 7, 0))
    gated = evaluate_policy(str(d), bench, None, workers=1, plots=False)
    assert gated["label"] == "cnsv2 policy (Kalman, unsure below 0.2 for 7)"
    assert (gated["options"]["unsure_confidence"], gated["options"]["unsure_steps"]) == (0.2, 7)
    # what the benchmarks build (benchmarks/bench_policy_loop.py) is the policy the eval runs
    from cnstrain.evaluate.policies import build_policy, card_spec
    from cnstrain.evaluate.smoothing import KalmanSmoothed

    built = build_policy(card_spec(str(d)))
    assert isinstance(built, KalmanSmoothed) and (built.policy.unsure_confidence, built.policy.unsure_steps) == (0.2, 7)
    assert not isinstance(build_policy(card_spec(str(d), kalman=False)), KalmanSmoothed)
    assert "unsure_confidence" not in evaluate_policy(str(d), bench, None, workers=1, plots=False,
                                                      unsure_confidence=0.0)["options"]
    mine = evaluate_policy(str(d), bench, None, workers=1, plots=False, unsure_confidence=0.3, unsure_after=20)
    assert mine["label"] == "cnsv2 policy (Kalman, unsure below 0.3 for 7 after 20)"
    assert [mine["options"][f"unsure_{k}"] for k in ("confidence", "steps", "after")] == [0.3, 7, 20]  # the card's steps
    (d / "card.json").write_text(json.dumps({"unsure": {"confidence": 0.2, "steps": 7, "after": 30}}))
    assert card_settings(d / "model.safetensors") == CardSettings(unsure=(0.2, 7, 30))
    m = write_manifest(bench, tmp_path / "t-card.json")
    (d / "card.json").write_text(json.dumps({"kalman": {"q": -1, "r": 0.01}}))
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    (d / "card.json").write_text(json.dumps({"unsure": {"confidence": 0.2, "steps": 2.5}}))
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    (d / "card.json").write_text(json.dumps({"unsure": {"confidence": 1.5, "steps": 2}}))
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--kalman-q", "0"]) == 2
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--unsure-steps", "0"]) == 2
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "o"), "--unsure-after", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--unsure-after must be at least 0" in err.pop()
    assert len(err) == 5 and str(d / "card.json") in err[0] and "kalman" in err[0]
    assert str(d / "card.json") in err[1] and "unsure" in err[1]
    assert str(d / "card.json") in err[2] and "unsure's confidence in (0, 1)" in err[2]
    assert "--kalman-q must be positive" in err[3]
    assert "--unsure-steps must be at least 1" in err[4]
    assert not (tmp_path / "o").exists()


def test_a_cards_adaptive_gain_applies_unless_overridden_and_a_bad_one_is_one_line(tmp_path, capsys):
    """A card's ``adaptive_gain`` is how the policy runs by default (its label and options say
    so, and the built policy carries it); ``--adaptive-gain 1 K`` runs it without; a broken card
    value or a bad option is one line naming the card or the option, with exit 2 and nothing written."""
    from cnstrain.evaluate.policies import build_policy, card_spec
    from cnstrain.model import save_model
    from cnstrain.policy import CardSettings, card_settings

    d = tmp_path / "policy"
    save_model(_tiny_model(), d / "model.safetensors")
    (d / "card.json").write_text(json.dumps({"adaptive_gain": {"at_zero": 3.0, "knee": 0.2}}))
    assert card_settings(d / "model.safetensors") == CardSettings(adaptive_gain=(3.0, 0.2, 0.0))
    assert build_policy(card_spec(str(d))).adaptive_gain == (3.0, 0.2, 0.0)
    assert build_policy(card_spec(str(d), adaptive_gain=(1.0, 1.0))).adaptive_gain is None
    bench = build_benchmark(BenchRecipe(name="t-gain", seed=7, episodes=1, camera=BenchCamera(64, 64),
                                        loop=LoopConfig(max_steps=3, stop_patience=1)))
    on = evaluate_policy(str(d), bench, None, workers=1, plots=False)
    assert on["label"] == "cnsv2 policy (gain x3 below 0.2)" and on["options"]["adaptive_gain"] == [3.0, 0.2, 0.0]
    off = evaluate_policy(str(d), bench, None, workers=1, plots=False, adaptive_gain=(1.0, 1.0))
    assert off["label"] == "cnsv2 policy" and "adaptive_gain" not in off["options"]
    m = write_manifest(bench, tmp_path / "t-gain.json")
    o = tmp_path / "o"
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(o), "--no-progress", "--no-plots",
                 "--adaptive-gain", "2", "0.5"]) == 0
    assert json.loads((o / "results.json").read_text())["options"]["adaptive_gain"] == [2.0, 0.5, 0.0]
    (d / "card.json").write_text(json.dumps({"adaptive_gain": {"at_zero": 3.0, "knee": 0.2, "confidence": 0.4}}))
    assert evaluate_policy(str(d), bench, None, workers=1, plots=False)["label"] == \
        "cnsv2 policy (gain x3 below 0.2 at confidence 0.4)"
    assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "x"), "--adaptive-gain",
                 "0.5", "0.2"]) == 2
    for bad in ({"at_zero": 3.0}, {"at_zero": 3.0, "knee": -0.2}, {"at_zero": "x", "knee": 0.2},
                {"at_zero": 3.0, "knee": 0.2, "confidence": 1.0}):
        (d / "card.json").write_text(json.dumps({"adaptive_gain": bad}))
        assert main(["eval", "--policy", str(d), "--bench", str(m), "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and "--adaptive-gain" in err[0] and "gain at zero must be in [1, 100]" in err[0]
    assert all(str(d / "card.json") in line and "adaptive_gain" in line for line in err[1:])
    assert not (tmp_path / "x").exists()


def test_results_of_a_recipe_with_overrides_name_them_and_rebuild_their_scenes(tmp_path, capsys):
    """A bench recipe run with --set: results.json names the recipe and the overrides, and
    --by-scene on those results without their scene fields builds the same episodes again."""
    recipe = tmp_path / "t-sets.toml"
    recipe.write_text('name = "t-sets"\nseed = 1\nepisodes = 2\n[camera]\nwidth = 64\nheight = 64\n')
    out = tmp_path / "run"
    assert main(["eval", "--policy", "pbvs-oracle", "--bench", str(recipe), "--set", "seed=5", "--out", str(out),
                 "--workers", "1", "--no-progress", "--no-plots"]) == 0
    capsys.readouterr()
    res = json.loads((out / "results.json").read_text())
    assert res["bench"]["source"] == str(recipe) and res["bench"]["sets"] == ["seed=5"]
    assert main(["eval", "--table", str(out), "--by-scene"]) == 0
    table = capsys.readouterr().out
    (out / "results.json").write_text(json.dumps(dict(res, episodes=[
        {k: v for k, v in r.items() if k not in ("ground", "objects")} for r in res["episodes"]])))
    assert main(["eval", "--table", str(out), "--by-scene"]) == 0
    assert capsys.readouterr().out == table
    # without the overrides the recipe builds other episodes (another hash): one line, exit 2
    (out / "results.json").write_text(json.dumps(dict(json.loads((out / "results.json").read_text()),
                                                      bench=dict(res["bench"], sets=[]))))
    assert main(["eval", "--table", str(out), "--by-scene"]) == 2
    assert "no scene traits" in capsys.readouterr().err
