"""cnsdata generate: determinism, worker-independence, resumption after SIGKILL, refusal."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cnsdata.dataset.generate import generate
from cnsdata.dataset.manifest import read_manifest
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.dataset.shards import read_shard, read_shard_info
from cnsdata.errors import UserError
from cnsdata.fileio import file_sha256
from cnsdata.geometry import Intrinsics, normalized_label, relative_pose

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "recipes/data/tiny.toml"


def small_recipe(**output):
    out = {"num_shards": 2, "samples_per_shard": 8, "samples_per_scene": 4}
    out.update(output)
    return load_data_recipe(TINY, {"output": out})


def shas(d):
    return {p.name: file_sha256(p) for p in sorted((Path(d) / "shards").glob("*"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    generate(small_recipe(), d, progress=False)
    return d


def test_same_recipe_twice_is_byte_identical(reference, tmp_path):
    generate(small_recipe(), tmp_path, progress=False)
    assert shas(tmp_path) == shas(reference)
    assert (tmp_path / "dataset.json").read_text() == (reference / "dataset.json").read_text()


def test_two_workers_give_the_same_dataset(reference, tmp_path):
    generate(small_recipe(), tmp_path, workers=2, progress=False)
    assert shas(tmp_path) == shas(reference)


def test_manifest_lists_finished_shards_and_samples_read_back(reference):
    m = read_manifest(reference)
    assert m.complete and m.num_samples == 16 and m.renderer == "pybullet-tinyrenderer"
    assert not list((reference / "shards").glob("*.partial"))
    seen = []
    for entry in m.shards:
        path = reference / "shards" / entry.name
        assert file_sha256(path) == entry.sha256
        info = read_shard_info(path)
        samples = list(read_shard(path))
        assert len(samples) == entry.samples
        for s in samples:
            seen.append(s.index)
            assert s.current_image.shape == (64, 64, 3) and s.desired_image.shape == (64, 64, 3)
            assert s.K == Intrinsics.canonical(64)
            assert s.d_star > 0 and s.scene_id in info.scenes
            np.testing.assert_allclose(s.label, normalized_label(relative_pose(s.T_world_des, s.T_world_cur), s.d_star), atol=1e-12)
            # d* is the depth of the scene centre in the desired view
            center = np.array(info.scenes[s.scene_id]["center"])
            depth = (np.linalg.inv(s.T_world_des) @ np.append(center, 1))[2]
            assert abs(depth - s.d_star) < 1e-9
    assert seen == list(range(16))


def test_changed_recipe_is_refused(reference):
    with pytest.raises(UserError, match="different recipe"):
        generate(load_data_recipe(TINY, {"output": {"num_shards": 2, "samples_per_shard": 8}, "seed": 1}), reference, progress=False)


def test_complete_dataset_does_nothing(reference, capsys):
    before = {p: p.stat().st_mtime_ns for p in (reference / "shards").glob("*")}
    generate(small_recipe(), reference, progress=False)
    assert "nothing to do" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (reference / "shards").glob("*")} == before


def test_sigkill_mid_run_then_resume_is_identical(tmp_path):
    recipe = small_recipe(num_shards=3, samples_per_shard=8)
    ref = tmp_path / "ref"
    generate(recipe, ref, progress=False)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "cnsdata", "generate", str(TINY), "--out", str(out), "--no-progress",
           "--set", "output.num_shards=3", "--set", "output.samples_per_shard=8", "--set", "output.samples_per_scene=4"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # Kill once the first shard is listed: the second is then being written.
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if json.loads((out / "dataset.json").read_text())["shards"]:
                break
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    listed = {s.name for s in read_manifest(out).shards}
    assert listed and len(listed) < 3
    for name in listed:  # only finished shards are ever listed
        assert (out / "shards" / name).is_file()
    # A stale partial and a truncated unlisted shard, as a kill can leave, are rebuilt.
    (out / "shards" / "shard-00002.mcap.partial").write_bytes(b"garbage")
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert shas(out) == shas(ref)


def test_corrupted_finished_shard_is_rebuilt(reference, tmp_path):
    import shutil

    d = tmp_path / "d"
    shutil.copytree(reference, d)
    p = d / "shards" / "shard-00001.mcap"
    p.write_bytes(p.read_bytes()[:100])
    generate(small_recipe(), d, progress=False)
    assert shas(d) == shas(reference)


def test_bad_recipe_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[output]\nsamples_per_shard = "many"\n')
    r = subprocess.run([sys.executable, "-m", "cnsdata", "generate", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "output.samples_per_shard" in lines[0]


@pytest.mark.ray
def test_ray_engine_gives_the_same_dataset(reference, tmp_path):
    pytest.importorskip("ray")
    generate(small_recipe(), tmp_path, workers=2, engine="ray", progress=False)
    assert shas(tmp_path) == shas(reference)


def test_stats_split_the_worker_time(tmp_path):
    """The benchmark's breakdown: scene assembly, loading into the renderer and the render
    calls are disjoint parts of the shard-building time, each counted."""
    from cnsdata.dataset.generate import ShardStats

    stats = ShardStats()
    generate(small_recipe(num_shards=1), tmp_path / "d", progress=False, stats=stats)
    assert stats.samples == 8 and stats.scenes == 2
    assert stats.assemble_s > 0 and stats.load_s > 0 and stats.render_s > 0
    assert stats.assemble_s + stats.load_s + stats.render_s < stats.wall_s
