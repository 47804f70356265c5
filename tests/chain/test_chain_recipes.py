"""Chain recipes: mistakes are one line naming the file and the key before anything runs, a
failing step stops the chain with one line naming it and its log, the shipped chain prints its
commands on a clean clone and runs the stages whose recipe hashes the shipped cards recorded,
and the recipe folders say which recipes are shipped."""

import json
from pathlib import Path

import pytest

from cnsdata.config import read_toml
from cnsdata.dataset.dagger import load_dagger_recipe
from cnsdata.dataset.recipe import load_data_recipe
from cnstrain.chain import build_steps, load_chain_recipe
from cnstrain.cli import main
from cnstrain.recipe import load_train_recipe

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = "recipes/chains/cpu-P-wide1-plane.toml"
EVAL = '[[steps]]\neval = "pbvs-oracle"\nbench = "manifests/benchmarks/sim-v1-near.json"\nout = "results/x"\n'
FIT = '[[steps]]\nfit = "recipes/train/tiny-P.toml"\n'


@pytest.fixture
def clean_clone(tmp_path, monkeypatch):
    """A working directory holding what a clean clone holds (no data, runs or results)."""
    for name in ("recipes", "manifests", "policies"):
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("text, message", [
    ('nam = "x"\n' + EVAL, "unknown key 'nam'"),
    (EVAL + "episode = 2\n", "unknown key 'steps[1].episode'"),
    (FIT + EVAL + 'episodes = "two"\n', "key 'steps[2].episodes': expected an integer"),
    ('[[steps]]\nout = "data/x"\n', "steps[1]: one of the keys generate, fit, dagger, export, eval names"),
    (FIT + 'generate = "recipes/data/tiny.toml"\n', "(it has generate, fit)"),
    ('[[steps]]\nfit = "recipes/train/no-such.toml"\n', "steps[1].fit: no such file 'recipes/train/no-such.toml'"),
    ('[[steps]]\nexport = "runs/never-made"\nout = "runs/p"\n', "steps[1] reads 'runs/never-made', which does not exist"),
    (EVAL + EVAL.replace("pbvs-oracle", "sift-pbvs"), "steps[2]: writes 'results/x', as steps[1] does"),
    (EVAL + 'name = "a b"\n', "steps[1].name: letters, digits"),
    (FIT + 'set = ["train.stepz=3"]\n', "steps[1]: recipes/train/tiny-P.toml: unknown key 'train.stepz'"),
    ('name = "x"\n', "key 'steps': expected one or more [[steps]] tables"),
    ('[[steps]]\ndagger = "runs/x"\nout = "data/d"\nrecipe = "recipes/data/tiny-dagger.toml"\nepisodes = 0\n',
     "episodes and workers must be at least 1"),
])
def test_a_bad_chain_is_one_line_naming_the_file_and_key(clean_clone, capsys, text, message):
    path = clean_clone / "bad.toml"
    path.write_text(text)
    assert main(["chain", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"cnstrain: error: {path}: ") and message in err, err
    assert not (clean_clone / "runs").exists()  # nothing ran


def test_a_failing_step_stops_the_chain_with_one_line_naming_it_and_its_log(clean_clone, capsys):
    path = clean_clone / "failing.toml"
    path.write_text('name = "failing"\n' + EVAL + "episodes = 0\n" + EVAL.replace("results/x", "results/y"))
    assert main(["chain", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    log = "runs/chains/failing/logs/01-eval-x.log"
    assert "\n" not in err and "step 1/2 (eval-x) failed (exit 2)" in err and log in err, err
    assert "--episodes must be at least 1" in err  # the command's own one-line error
    assert "--episodes must be at least 1" in (clean_clone / log).read_text()
    assert json.loads((clean_clone / "runs/chains/failing/steps/eval-x.json").read_text())["status"] == "failed"
    assert not (clean_clone / "runs/chains/failing/steps/eval-y.json").exists()  # the chain stopped


def test_the_shipped_chain_prints_its_commands_on_a_clean_clone(clean_clone, capsys):
    assert main(["chain", SHIPPED, "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    notes = [ln for ln in out if ln.startswith("# [")]
    commands = [ln for ln in out if not ln.startswith("#")]
    assert len(notes) == len(commands) == 45 and all(n.endswith(": to run") for n in notes)
    fits = [c.split()[2] for c in commands if c.startswith("cnstrain fit ")]
    assert fits == [f"recipes/train/{n}.toml" for n in ("cpu-P-near", "cpu-P-near-dagger", "cpu-P-near-teacher",
                                                        "cpu-P-near-truth", "cpu-P-near-refine", "cpu-P-near-error-short",
                                                        "cpu-P-wide1")]
    assert commands[0].startswith("cnsdata generate recipes/data/cpu-128-near.toml --out data/cpu-128-near")
    assert "cnstrain dagger --run runs/cpu-P-near --out data/cpu-128-near-dagger" in commands[3]
    predecessor = next(c for c in commands if "--out policies/cpu-P-near-error-short-plane" in c)
    assert predecessor.startswith("cnstrain export runs/cpu-P-near-error-short ")
    assert "--model refine_lk=true --model refine_plane=true" in predecessor
    assert commands[-1].startswith("cnstrain export runs/cpu-P-wide1 --out policies/cpu-P-wide1-plane")
    assert "--model refine_lk=true --model refine_plane=true --model turn_select=aligned" in commands[-1]
    gate = "--unsure-confidence 0.165 --unsure-steps 10 --unsure-after 30"  # as the shipped card's gate
    card = json.loads((ROOT / "policies/cpu-P-wide1-plane/card.json").read_text())
    u = card["unsure"]
    assert gate == f"--unsure-confidence {u['confidence']!r} --unsure-steps {u['steps']} --unsure-after {u['after']}"
    evaluated = next(c for c in commands if "--out runs/export/cpu-P-wide1-plane " in c)
    assert gate in commands[-1] and gate in evaluated
    wide = [c for c in commands if c.startswith("cnstrain eval --policy runs/export/cpu-P-wide1-plane ")]
    assert len(wide) == 11  # every benchmark set
    assert sum(c.startswith("cnstrain eval ") for c in commands) == 9 + 11 + 8
    assert not (clean_clone / "runs").exists()


def test_the_replay_chain_is_the_shipped_wide_stage_from_the_committed_predecessor(clean_clone, capsys):
    """recipes/chains/cpu-P-wide1-replay.toml: the shipped chain's four data steps as they are,
    the wide stage's recipe with only its start changed, and the shipped card's export settings."""
    replay = build_steps(load_chain_recipe("recipes/chains/cpu-P-wide1-replay.toml"), "recipes/chains/cpu-P-wide1-replay.toml")
    shipped = {s.name: s for s in build_steps(load_chain_recipe(SHIPPED), SHIPPED)}
    data = [s for s in replay if s.kind == "generate"]
    assert [s.output for s in data] == [f"data/cpu-128-{n}" for n in ("near", "approach", "cns", "default")]
    assert all(s.argv == shipped[s.name].argv and s.recipe_hash == shipped[s.name].recipe_hash for s in data)
    (fit,) = [s for s in replay if s.kind == "fit"]
    assert fit.inputs[-1] == "policies/cpu-P-near-error-short-plane" and fit.output == "runs/cpu-P-wide1-replay"
    theirs = load_train_recipe("recipes/train/cpu-P-wide1.toml").to_dict()
    mine = load_train_recipe("recipes/train/cpu-P-wide1.toml", ["train.init_from=policies/cpu-P-near-error-short-plane"]).to_dict()
    assert theirs["train"].pop("init_from") == "runs/export/cpu-P-near-error-short"
    assert mine["train"].pop("init_from") == "policies/cpu-P-near-error-short-plane" and mine == theirs
    final = shipped["export-cpu-P-wide1-plane"].argv
    settings = final[final.index("--kalman"):final.index("--about")]
    assert all(" ".join(settings) in " ".join(s.argv) for s in replay if s.kind == "export")
    assert not set(s.output for s in replay if s.kind != "generate") & set(s.output for s in shipped.values())
    assert main(["chain", "recipes/chains/cpu-P-wide1-replay.toml", "--dry-run"]) == 0
    assert not (clean_clone / "runs").exists()


def _recorded_hashes(node) -> set[str]:
    """Every recipe hash a card records: its own run's, its data's, its stages' and modules'."""
    if isinstance(node, dict):
        own = {node["recipe_hash"]} if isinstance(node.get("recipe_hash"), str) else set()
        return own.union(*(_recorded_hashes(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(*(_recorded_hashes(v) for v in node))
    return set()


def test_the_shipped_chain_runs_the_stages_its_weights_came_from(clean_clone):
    """The policies' cards recorded, when the shipped weights were trained, the hash of every
    stage's resolved recipe and of every dataset; the chain's steps resolve to them."""
    recorded = set().union(*(_recorded_hashes(json.loads(p.read_text())) for p in (ROOT / "policies").glob("*/card.json")))
    steps = build_steps(load_chain_recipe(SHIPPED), SHIPPED)
    hashed = [s for s in steps if s.kind in ("generate", "fit", "dagger")]
    assert len(hashed) == 12
    assert [s.name for s in hashed if s.recipe_hash not in recorded] == []


def _ancestors(path: Path) -> list[Path]:
    out = [path.resolve()]
    while "extends" in (data := read_toml(out[-1])):
        out.append((out[-1].parent / data["extends"]).resolve())
    return out


def test_the_recipe_folders_say_which_recipes_are_shipped(monkeypatch):
    """recipes/data and recipes/train hold what the chains of recipes/chains run (and the
    tiny CI recipes); the experiments live in recipes/experiments and still load."""
    monkeypatch.chdir(ROOT)
    run = set()
    for chain in (ROOT / "recipes/chains").glob("*.toml"):
        for step in build_steps(load_chain_recipe(chain), chain):
            if step.recipe and step.kind in ("generate", "fit", "dagger"):
                assert "experiments" not in step.recipe, (chain.name, step.name)
                run.update(_ancestors(ROOT / step.recipe))
    shipped = [p.resolve() for folder in ("data", "train") for p in (ROOT / "recipes" / folder).glob("*.toml")]
    assert [p.name for p in shipped if p not in run and not p.name.startswith("tiny")] == []
    experiments = sorted((ROOT / "recipes/experiments").rglob("*.toml"))
    assert len(experiments) >= 30
    for p in experiments:
        if p.parent.name == "train":
            load_train_recipe(p)
        elif "[dagger]" in p.read_text():
            load_dagger_recipe(p)
        else:
            load_data_recipe(p)


def test_a_second_run_of_a_running_chain_is_refused(clean_clone, capsys):
    import fcntl

    state = clean_clone / "runs/chains/tiny"
    state.mkdir(parents=True)
    with open(state / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # as a running `cnstrain chain` holds it
        assert main(["chain", "recipes/chains/tiny.toml"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "another cnstrain chain is running this chain" in err
    assert not (state / "steps").exists()


def test_an_export_step_stores_the_gate_and_gain_it_is_given(clean_clone):
    """``unsure_confidence`` / ``unsure_steps`` / ``unsure_after`` and ``adaptive_gain`` of an
    export step reach the card (``cnstrain export --unsure-*``, ``--adaptive-gain``), and the
    policy built from the folder runs with them."""
    from cnstrain.policy import NeuralPolicy

    path = clean_clone / "gated.toml"
    path.write_text('[[steps]]\nexport = "policies/cpu-P-wide1-plane"\nout = "runs/gated"\nkalman = true\n'
                    'unsure_confidence = 0.25\nunsure_steps = 4\nunsure_after = 12\nadaptive_gain = [3.0, 0.2]\n')
    assert main(["chain", str(path)]) == 0
    card = json.loads((clean_clone / "runs/gated/card.json").read_text())
    assert card["unsure"] == {"confidence": 0.25, "steps": 4, "after": 12} and card["kalman"] == {"q": 1.0, "r": 0.001}
    policy = NeuralPolicy.from_checkpoint(clean_clone / "runs/gated")
    assert (policy.unsure_confidence, policy.unsure_steps, policy.unsure_after) == (0.25, 4, 12)
    assert card["adaptive_gain"] == {"at_zero": 3.0, "knee": 0.2, "confidence": 0.0}
    assert policy.adaptive_gain == (3.0, 0.2, 0.0)
    shipped = (ROOT / "policies/cpu-P-wide1-plane/model.safetensors").read_bytes()
    assert (clean_clone / "runs/gated/model.safetensors").read_bytes() == shipped  # the same weights, byte for byte
