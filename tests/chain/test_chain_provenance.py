"""The digests a chain records of what each step made (cnstrain.chain.provenance): what they
ignore (a file's header, timings, a manifest's revision) and what they do not (one tensor
element, one episode's outcome, one shard), and one line for a reference that holds none.
End to end through a real chain: tests/chain/test_chain_run.py."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from cnsdata.errors import UserError
from cnstrain.chain.provenance import (Row, comparison_report, dataset_digest, reference_digests, results_digest,
                                       weights_difference, weights_digest)


def tensors(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"a.weight": torch.randn(4, 3, generator=g), "b.bias": torch.randn(5, generator=g).half(),
            "c.empty": torch.zeros(0), "d.steps": torch.arange(3)}


def test_weights_digest_reads_the_tensors_not_the_file(tmp_path):
    t = tensors()
    save_file(t, tmp_path / "one.safetensors")
    save_file(dict(reversed(list(t.items()))), tmp_path / "two.safetensors", metadata={"written": "another day"})
    assert (tmp_path / "one.safetensors").read_bytes() != (tmp_path / "two.safetensors").read_bytes()
    assert weights_digest(tmp_path / "one.safetensors") == weights_digest(tmp_path / "two.safetensors")
    for change in ({"a.weight": t["a.weight"].clone().index_put_((torch.tensor([1]), torch.tensor([2])), torch.tensor(7.0))},
                   {"b.bias": t["b.bias"].float()},  # the same values in another dtype
                   {"d.steps": t["d.steps"].reshape(1, 3)}):
        save_file({**t, **change}, tmp_path / "changed.safetensors")
        assert weights_digest(tmp_path / "changed.safetensors") != weights_digest(tmp_path / "one.safetensors"), change


def test_weights_difference_counts_the_elements_and_the_largest_change(tmp_path):
    t = tensors()
    save_file(t, tmp_path / "one.safetensors")
    nudged = t["a.weight"].clone()
    nudged[0, 0] += 0.5
    nudged[3, 2] -= 0.125
    save_file({**t, "a.weight": nudged}, tmp_path / "two.safetensors")
    assert weights_difference(tmp_path / "one.safetensors", tmp_path / "two.safetensors") == \
        "2 of 20 elements (10 %), by at most 0.5"
    assert weights_difference(tmp_path / "one.safetensors", tmp_path / "one.safetensors").startswith("0 of 20")
    save_file({**t, "b.bias": t["b.bias"].float()}, tmp_path / "three.safetensors")
    assert weights_difference(tmp_path / "one.safetensors", tmp_path / "three.safetensors") == \
        "b.bias has another shape or dtype"


def test_results_digest_leaves_out_the_timings_and_the_scene_traits(tmp_path):
    episodes = [{"index": 0, "success": True, "steps": 120, "te_mm": 1.25, "act_seconds": 3.5},
                {"index": 1, "success": False, "steps": 600, "te_mm": 212.0, "act_seconds": 19.0}]

    def digest(eps, **top):
        d = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        (d / "results.json").write_text(json.dumps({"summary": {}, "episodes": eps, **top}))
        return results_digest(d)

    base = digest(episodes)
    assert digest([{**e, "act_seconds": 2 * e["act_seconds"]} for e in episodes], loop={"fps": 17}) == base
    # the benchmark's scene traits, which results written before 2026-12-24 lack
    assert digest([{**e, "ground": "checker", "objects": 2} for e in episodes]) == base
    assert digest([episodes[0], {**episodes[1], "te_mm": 212.00000001}]) != base
    assert digest(episodes[::-1]) != base
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken/results.json").write_text("{")
    with pytest.raises(UserError, match="results.json"):
        results_digest(tmp_path / "broken")


def test_dataset_digest_is_the_shard_list(tmp_path):
    """Two manifests of the same shards written by other revisions agree; another shard does not."""
    from cnsdata.dataset.manifest import Manifest, ShardEntry, write_manifest

    def manifest(folder, shards, revision):
        d = tmp_path / folder
        d.mkdir()
        write_manifest(d, Manifest(kind="offline", recipe={"name": "x"}, recipe_hash="h", versions={"numpy": revision},
                                   git_revision=revision, renderer="tiny", shards=shards, planned_shards=2))
        return dataset_digest(d)

    shards = [ShardEntry("shard-000000.mcap", 64, "ab" * 32, 0), ShardEntry("shard-000001.mcap", 64, "cd" * 32, 64)]
    base = manifest("one", shards, "rev1")
    assert manifest("two", shards[::-1], "rev2") == base
    assert manifest("three", [shards[0], ShardEntry("shard-000001.mcap", 64, "ce" * 32, 64)], "rev1") != base


def test_a_reference_without_digests_is_one_line(tmp_path):
    with pytest.raises(UserError, match="neither a policy folder"):
        reference_digests(tmp_path)
    (tmp_path / "card.json").write_text(json.dumps({"chain": {"recipe": "r.toml", "steps": [
        {"step": "fit-x", "kind": "fit", "recipe": "x.toml", "out": "runs/x"}]}}))
    with pytest.raises(UserError, match="records no output digests"):
        reference_digests(tmp_path)
    (tmp_path / "card.json").write_text("{")
    with pytest.raises(UserError, match="not readable JSON"):
        reference_digests(tmp_path)
    (tmp_path / "card.json").unlink()
    (tmp_path / "steps").mkdir()
    (tmp_path / "steps/fit-x.json").write_text(json.dumps({"status": "running", "output_digest": "1" * 64}))
    with pytest.raises(UserError, match="no finished step"):
        reference_digests(tmp_path)
    (tmp_path / "steps/fit-x.json").write_text(json.dumps({"status": "done", "output_digest": "1" * 64}))
    assert reference_digests(tmp_path).digests == {"fit-x": "1" * 64}


def test_the_report_names_the_first_step_that_differs():
    rows = [Row(1, "generate-a", "generate", "1" * 64, "1" * 64), Row(2, "fit-b", "fit", "2" * 64, None),
            Row(3, "dagger-c", "dagger", "3" * 64, "4" * 64), Row(4, "fit-d", "fit", "5" * 64, "6" * 64),
            Row(5, "eval-e", "eval", None, "7" * 64)]
    text = comparison_report(rows, "the card x")
    assert [r.verdict for r in rows] == ["equal", "not recorded there", "differs", "differs", "not made here"]
    assert "the runs part at step 3 (dagger-c): its shards differ, after 1 equal step; 2 of 3 compared steps differ" in text
    assert "all 1 compared steps are equal" in comparison_report(rows[:2], "x")
