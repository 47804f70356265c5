"""cnsdata validate: a clean dataset passes; each planted fault is caught, naming the shard."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cnsdata.dataset.generate import generate
from cnsdata.dataset.manifest import read_manifest, write_manifest
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.dataset.shards import ShardWriter, encode_image, read_shard, read_shard_info
from cnsdata.dataset.validate import validate

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    recipe = load_data_recipe(
        ROOT / "recipes/data/tiny.toml",
        {"output": {"num_shards": 3, "samples_per_shard": 8, "samples_per_scene": 4}, "split_weights": [0.5, 0.5, 0.0]},
    )
    generate(recipe, d, progress=False)
    return d


@pytest.fixture
def ds(clean, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(clean, d)
    return d


def rewrite(ds, name, mutate_sample=None, mutate_scenes=None):
    """Rewrite one shard with altered content and list its new sha256, so that only the
    content checks (not the checksum) can catch the change."""
    path = ds / "shards" / name
    info = read_shard_info(path)
    samples = list(read_shard(path, decode_images=False))
    scenes = dict(info.scenes)
    if mutate_scenes:
        mutate_scenes(scenes)
    with ShardWriter(path, info.metadata["cnsv2.provenance"]) as w:
        for i, s in enumerate(samples):
            w.add_scene(s.scene_id, scenes[s.scene_id])
            if mutate_sample:
                mutate_sample(i, s)
            w.add(s)
    m = read_manifest(ds)
    m.shard(name).sha256 = w.sha256
    write_manifest(ds, m)


def problems(ds, deep=0):
    r = validate(ds, deep=deep, workers=1)
    return r, [f"{p['shard']}: {p['message']}" for p in r["problems"]]


def test_clean_dataset_passes(clean):
    r, probs = problems(clean, deep=3)
    assert r["ok"], probs
    assert r["samples_checked"] == 24 and r["shards_checked"] == 3


def test_truncated_shard(ds):
    p = ds / "shards/shard-00001.mcap"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    r, probs = problems(ds)
    assert not r["ok"] and any(x.startswith("shard-00001.mcap") and "sha256" in x for x in probs)
    assert any(x.startswith("shard-00001.mcap") and ("truncated" in x or "corrupt" in x or "readable" in x) for x in probs)


def test_flipped_bytes_inside_a_chunk(ds):
    p = ds / "shards/shard-00002.mcap"
    data = bytearray(p.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 8] = bytes(b ^ 0x5A for b in data[mid : mid + 8])
    p.write_bytes(bytes(data))
    r, probs = problems(ds)
    assert any(x.startswith("shard-00002.mcap") and "corrupt" in x for x in probs), probs


def test_missing_and_unlisted_shards(ds):
    (ds / "shards/shard-00000.mcap").unlink()
    shutil.copy(ds / "shards/shard-00001.mcap", ds / "shards/shard-00099.mcap")
    (ds / "shards/shard-00003.mcap.partial").write_bytes(b"x")
    r, probs = problems(ds)
    assert any(x.startswith("shard-00000.mcap") and "missing" in x for x in probs)
    assert any(x.startswith("shard-00099.mcap") and "not listed" in x for x in probs)
    assert any(w["shard"] == "shard-00003.mcap.partial" for w in r["warnings"])
    assert r["samples_checked"] == 16  # the partial and the unlisted shard are never counted


def test_altered_label(ds):
    def alter(i, s):
        if i == 3:
            s.label = s.label + np.array([0, 0, 1e-3, 0, 0, 0])

    rewrite(ds, "shard-00001.mcap", alter)
    r, probs = problems(ds)
    hits = [p for p in r["problems"] if "label disagrees" in p["message"]]
    assert len(hits) == 1 and hits[0]["shard"] == "shard-00001.mcap" and hits[0]["sample"] == 8 + 3


def test_blank_image_and_size_mismatch(ds):
    def alter(i, s):
        if i == 1:
            s.current_image = encode_image(np.full((64, 64, 3), 128, np.uint8), "png")
        if i == 2:
            s.desired_image = encode_image(np.random.default_rng(0).integers(0, 255, (32, 48, 3), dtype=np.uint8), "png")

    rewrite(ds, "shard-00000.mcap", alter)
    r, probs = problems(ds)
    assert "shard-00000.mcap: current image is blank" in probs
    assert any(x.startswith("shard-00000.mcap") and "48 x 32" in x and "calibration" in x for x in probs)


def test_mesh_leaking_across_splits(ds):
    splits = {sid: spec for p in sorted((ds / "shards").glob("*.mcap")) for sid, spec in read_shard_info(p).scenes.items()}
    by_split = {}
    for sid, spec in splits.items():
        by_split.setdefault(spec["split"], []).append(spec)
    assert {"train", "val"} <= set(by_split), "the fixture needs scenes of two splits"
    donor = by_split["train"][0]["objects"][0]
    victim = by_split["val"][0]
    shard = next(p.name for p in sorted((ds / "shards").glob("*.mcap")) if victim["scene_id"] in read_shard_info(p).scenes)

    def leak(scenes):
        obj = dict(scenes[victim["scene_id"]]["objects"][0])
        obj["mesh_id"], obj["catalog"] = donor["mesh_id"], donor["catalog"]
        scenes[victim["scene_id"]] = {**scenes[victim["scene_id"]], "objects": [obj] + scenes[victim["scene_id"]]["objects"][1:]}

    rewrite(ds, shard, mutate_scenes=leak)
    r, probs = problems(ds)
    assert any("leaks across splits" in x and donor["mesh_id"] in x for x in probs), probs


def test_cli_exit_codes_and_json(clean, ds):
    ok = subprocess.run([sys.executable, "-m", "cnsdata", "validate", str(clean), "--json"], capture_output=True, text=True)
    assert ok.returncode == 0 and json.loads(ok.stdout)["ok"] is True
    (ds / "shards/shard-00002.mcap").unlink()
    bad = subprocess.run([sys.executable, "-m", "cnsdata", "validate", str(ds)], capture_output=True, text=True)
    assert bad.returncode == 1 and "shard-00002.mcap: listed in dataset.json but the file is missing" in bad.stdout
    missing = subprocess.run([sys.executable, "-m", "cnsdata", "validate", str(ds / "nope")], capture_output=True, text=True)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
