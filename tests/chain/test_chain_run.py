"""recipes/chains/tiny.toml end to end, for real (tiny data, two short stages around a DAgger
round, the exports and a few episodes): Ctrl-C in the middle and the same command again give
the weights of an uninterrupted run; a finished chain run again redoes nothing (no output
touched); a changed step reruns with the steps that read it and no other; a resuming step whose
inputs changed under its output is refused; each step's digest of what it made goes into the
card, and ``--compare`` finds the step where two runs part."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cnstrain.chain.provenance import dataset_digest, results_digest, weights_digest

ROOT = Path(__file__).resolve().parents[2]
CHAIN = "recipes/chains/tiny.toml"


def chain(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cnstrain", "chain", CHAIN], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def statuses(stdout: str) -> dict[str, str]:
    """Step name -> status, from the summary table."""
    rows = [ln.split("|") for ln in stdout.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    return {r[2].strip(): r[3].strip() for r in rows}


def outputs(cwd: Path) -> dict[str, tuple[str, int]]:
    """Every file the steps wrote: its sha256 and modification time (ns)."""
    out = {}
    for top in ("data", "runs", "results"):
        for p in sorted((cwd / top).rglob("*")):
            if p.is_file() and "chains/tiny/steps" not in str(p) and "chains/tiny/summary" not in str(p):
                out[str(p.relative_to(cwd))] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A working directory with the repository's recipes and manifests, as a clean clone has them
    (the chains folder a copy, which the tests below edit)."""
    d = tmp_path_factory.mktemp("chain")
    (d / "manifests").symlink_to(ROOT / "manifests")
    for folder in (ROOT / "recipes").iterdir():
        if folder.name != "chains":
            (d / "recipes").mkdir(exist_ok=True)
            (d / "recipes" / folder.name).symlink_to(folder)
    (d / "recipes/chains").mkdir()
    (d / CHAIN).write_text((ROOT / CHAIN).read_text())
    return d


def edited_chain(work: Path, old: str, new: str) -> subprocess.CompletedProcess:
    """The chain run once with ``old`` replaced by ``new`` in its recipe (then restored)."""
    text = (ROOT / CHAIN).read_text()
    assert text.count(old) == 1
    (work / CHAIN).write_text(text.replace(old, new))
    try:
        return chain(work)
    finally:
        (work / CHAIN).write_text(text)


@pytest.fixture(scope="module")
def interrupted_then_finished(work):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) once a training stage is
    under way, then the same command again."""
    proc = subprocess.Popen([sys.executable, "-m", "cnstrain", "chain", CHAIN], cwd=work, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    record = work / "runs/chains/tiny/steps/fit-tiny-P.json"
    deadline = time.time() + 120
    while time.time() < deadline and not (record.is_file() and (work / "runs/tiny-P/recipe.json").is_file()):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    first = (proc.returncode, out, err)
    second = chain(work)
    return first, second


def test_ctrl_c_stops_the_chain_and_the_same_command_goes_on(work, interrupted_then_finished):
    (rc, out, err), second = interrupted_then_finished
    assert rc == 130, out + err
    assert "interrupted during step" in err and "run the same command again" in err
    assert second.returncode == 0, second.stdout + second.stderr
    st = statuses(second.stdout)
    assert st["generate-tiny"] == "skipped (done before)"  # finished before the interruption
    assert len(st) == 8 and all(s in ("ran", "skipped (done before)") for s in st.values()), st


def test_the_resumed_stage_equals_an_uninterrupted_run(work, interrupted_then_finished):
    ref = work / "reference-tiny-P"
    subprocess.run([sys.executable, "-m", "cnstrain", "fit", "recipes/train/tiny-P.toml", "--run-dir", str(ref),
                    "--set", "train.steps=20", "--set", "train.val_every=10", "--set", "train.checkpoint_every=10",
                    "--set", "train.threads=1", "--no-progress"], cwd=work, check=True, capture_output=True)
    final = "checkpoints/step-00000020/model.safetensors"
    assert (work / "runs/tiny-P" / final).read_bytes() == (ref / final).read_bytes()


def test_what_the_chain_made(work, interrupted_then_finished):
    from cnsdata.dataset.manifest import read_manifest

    assert read_manifest(work / "data/tiny").complete
    assert read_manifest(work / "data/tiny-dagger").num_samples > 0
    shipped, for_eval = work / "runs/chains/tiny/shipped", work / "runs/chains/tiny/policy"
    # Two exports of the same run with the same settings: the evaluated weights are the shipped ones.
    assert (shipped / "model.safetensors").read_bytes() == (for_eval / "model.safetensors").read_bytes()
    card = json.loads((shipped / "card.json").read_text())
    ev = json.loads((work / "results/chain-tiny/policy-near/results.json").read_text())
    oracle = json.loads((work / "results/chain-tiny/pbvs-oracle-near/results.json").read_text())
    assert [e["successes"] for e in card["closed_loop"]] == [ev["summary"]["successes"]]
    assert [e["successes"] for e in card["baselines"]] == [oracle["summary"]["successes"]] == [2]
    assert card["chain"]["recipe"] == CHAIN and card["kalman"] == {"q": 1.0, "r": 0.001}
    readme = (shipped / "README.md").read_text()
    assert "`cnstrain chain recipes/chains/tiny.toml`" in readme
    assert "| `sim-v1-near` | 0/2 |" in readme or f"| `sim-v1-near` | {ev['summary']['successes']}/2" in readme
    assert "`recipes/data/tiny.toml` -> `data/tiny`: 48 samples" in readme


def test_a_finished_chain_run_again_redoes_nothing(work, interrupted_then_finished):
    before = outputs(work)
    again = chain(work)
    assert again.returncode == 0, again.stderr
    assert set(statuses(again.stdout).values()) == {"skipped (done before)"}
    assert outputs(work) == before  # not a byte nor a timestamp changed, logs included


def compare(work: Path, ref: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cnstrain", "chain", CHAIN, "--compare", str(ref)], cwd=work,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def card_before_change(work, interrupted_then_finished, tmp_path_factory):
    """The exported card and weights as the chain first made them, kept aside."""
    keep = tmp_path_factory.mktemp("kept") / "runs/chains/tiny/shipped"
    keep.parent.mkdir(parents=True)
    import shutil

    shutil.copytree(work / "runs/chains/tiny/shipped", keep)
    return keep


def test_the_card_records_what_each_step_made(work, interrupted_then_finished, card_before_change):
    steps = json.loads((card_before_change / "card.json").read_text())["chain"]["steps"]
    got = {s["step"]: s.get("output_digest") for s in steps}
    # every step before the final export, read back from what is on disk now
    assert got["generate-tiny"] == dataset_digest(work / "data/tiny")
    assert got["dagger-tiny-dagger"] == dataset_digest(work / "data/tiny-dagger")
    assert got["fit-tiny-P"] == weights_digest(work / "runs/tiny-P")
    assert got["export-for-eval"] == weights_digest(work / "runs/chains/tiny/policy")
    assert got["eval-chain-tiny-policy-near"] == results_digest(work / "results/chain-tiny/policy-near")
    assert got["export-chains-tiny-shipped"] is None  # the export writing the card cannot know its own
    assert len({d for d in got.values() if d}) == 7
    # the two exports of one run hold the same tensors, in files whose cards differ
    assert weights_digest(card_before_change) == got["export-for-eval"]
    readme = (card_before_change / "README.md").read_text()
    assert "what 7 of its 8 steps made is recorded in card.json" in readme
    assert "`cnstrain chain recipes/chains/tiny.toml --compare runs/chains/tiny/shipped`" in readme


def test_compared_with_its_own_card_every_step_is_equal(work, card_before_change):
    p = compare(work, card_before_change)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "all 8 compared steps are equal" in p.stdout  # seven recorded, the folder's own weights the eighth


def test_a_changed_step_reruns_with_what_reads_it(work, interrupted_then_finished):
    oracle = 'out = "results/chain-tiny/pbvs-oracle-near"\nepisodes = 2'
    p = edited_chain(work, oracle, oracle.replace("episodes = 2", "episodes = 1"))
    assert p.returncode == 0, p.stdout + p.stderr
    ran = {k for k, v in statuses(p.stdout).items() if v == "ran"}
    assert ran == {"eval-chain-tiny-pbvs-oracle-near", "export-chains-tiny-shipped"}
    res = json.loads((work / "results/chain-tiny/pbvs-oracle-near/results.json").read_text())
    card = json.loads((work / "runs/chains/tiny/shipped/card.json").read_text())
    assert res["summary"]["episodes"] == card["baselines"][0]["episodes"] == 1


def test_compare_names_the_step_where_two_runs_part(work, card_before_change):
    """After the oracle's evaluation ran with one episode instead of two, against the card of
    the first run: that step differs, the steps before it and the weights after it do not."""
    p = compare(work, card_before_change)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "the runs part at step 7 (eval-chain-tiny-pbvs-oracle-near): its episodes differ, after 6 equal steps" in p.stdout
    assert "1 of 8 compared steps differ" in p.stdout
    gone = compare(work, work / "nowhere")
    assert gone.returncode == 2 and "\n" not in gone.stderr.strip() and "nowhere" in gone.stderr


def test_a_resuming_step_whose_inputs_changed_is_refused(work, interrupted_then_finished):
    p = edited_chain(work, '"train.steps=20"', '"train.steps=21"')
    assert p.returncode == 2
    err = p.stderr.strip()
    assert "\n" not in err and "step 2 (fit-tiny-P)" in err and "delete runs/tiny-P" in err
    assert "running" not in p.stdout  # nothing was started
