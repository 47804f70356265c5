"""Datasets in an object store (a real S3-compatible server, tests/s3server.py): generate into
it gives the bytes of a local build, a SIGKILLed build resumes to them, validate and inspect
read it and catch a damaged object, and bad buckets, keys and endpoints are one line that
loses nothing."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cnsdata.cli import main
from cnsdata.dataset.inspect import collect
from cnsdata.dataset.manifest import read_manifest
from cnsdata.dataset.validate import validate
from cnsdata.storage import open_root

from s3server import local_bytes, store_bytes, upload_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "recipes/data/tiny.toml"
# conftest.py's tiny_dataset, as command-line overrides: the local build to compare with
TINY_SETS = ["--set", "output.num_shards=4", "--set", "output.samples_per_shard=8", "--set", "output.samples_per_scene=2"]

pytestmark = [pytest.mark.store, pytest.mark.usefixtures("shared_cache")]


def generate_cmd(url: str, *extra: str) -> list[str]:
    return ["generate", str(TINY), "--out", url, "--no-progress", *TINY_SETS, *extra]


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture(scope="module")
def built(s3):
    """tiny_dataset's recipe generated into the store, the endpoint given as --storage-option
    rather than by the environment."""
    url = s3.url("generated")
    env = pytest.MonkeyPatch()
    env.delenv("AWS_ENDPOINT_URL")
    try:
        assert main(generate_cmd(url, "--storage-option", f"endpoint_url={s3.endpoint}")) == 0
    finally:
        env.undo()
    return url


def test_generate_into_the_store_gives_the_bytes_of_a_local_build(built, tiny_dataset, capsys):
    assert store_bytes(built) == local_bytes(tiny_dataset)  # every shard and the manifest
    capsys.readouterr()
    assert main(generate_cmd(built)) == 0  # complete: nothing to do, nothing rewritten
    assert "nothing to do" in capsys.readouterr().out
    assert store_bytes(built) == local_bytes(tiny_dataset)


def test_validate_and_inspect_read_the_store(built, tiny_dataset):
    result = validate(built, workers=1)
    assert result["ok"] and result["samples_checked"] == 32 and result["dataset"] == built, result
    store, local = collect(built)["summary"], collect(tiny_dataset)["summary"]
    assert store.pop("dataset") == built and local.pop("dataset") == str(tiny_dataset)
    assert store == local
    from cnsdata.interop.usd import find_scene_sample

    a, b = find_scene_sample(built, "3", 7), find_scene_sample(tiny_dataset, "3", 7)  # export-usd's reading
    assert a.spec == b.spec and a.sample_id == b.sample_id and (a.T_world_cur == b.T_world_cur).all()


def test_validate_catches_a_damaged_and_a_missing_object(s3, tiny_dataset, capsys):
    url = upload_dataset(tiny_dataset, s3.url("damaged"))
    root = open_root(url)
    data = bytearray(root.read_bytes("shards/shard-00001.mcap"))
    data[len(data) // 2: len(data) // 2 + 16] = bytes(16)  # zeros inside a chunk
    root.write_bytes("shards/shard-00001.mcap", bytes(data))
    root.delete("shards/shard-00002.mcap")
    capsys.readouterr()
    assert main(["validate", url, "--workers", "1"]) == 1
    out = capsys.readouterr()
    lines = out.out.splitlines()
    assert any(ln.startswith("shard-00001.mcap: sha256") and "differs from the manifest" in ln for ln in lines), lines
    assert any(ln.startswith("shard-00001.mcap") and "corrupt" in ln.lower() for ln in lines), lines
    assert "shard-00002.mcap: listed in dataset.json but the file is missing" in lines
    assert not any("shard-00000" in ln or "shard-00003" in ln for ln in lines)
    assert f"cnsdata validate: {url}: " in out.err and "problem(s)" in out.err


def test_sigkill_mid_build_then_rerun_gives_the_same_bytes(s3, tiny_dataset):
    url = s3.url("killed")
    cmd = [sys.executable, "-m", "cnsdata", *generate_cmd(url)]
    env = {**os.environ, **s3.env()}
    root = open_root(url)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 60
    listed = []
    while time.time() < deadline and not listed:  # kill once the first shard is listed
        try:
            listed = json.loads(root.read_bytes("dataset.json"))["shards"]
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    m = read_manifest(url)
    assert 1 <= len(m.shards) < 4
    present = root.list_files("shards")
    for e in m.shards:  # a listed shard is always there, whole
        assert e.name in present
    assert not [n for n in present if not n.endswith(".mcap")]  # nothing partial is ever visible
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    assert store_bytes(url) == local_bytes(tiny_dataset)


def test_bad_bucket_key_and_endpoint_are_one_line_and_lose_nothing(s3, built, tiny_dataset, capsys, monkeypatch):
    capsys.readouterr()
    assert main(["validate", "s3://no-such-bucket/ds"]) == 2
    line = one_line_error(capsys)
    assert "s3://no-such-bucket/ds" in line and "does not exist" in line
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret")
    assert main(generate_cmd(built)) == 2  # resuming a complete dataset with a refused key
    line = one_line_error(capsys)
    assert built in line and "access denied" in line
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", s3.env()["AWS_SECRET_ACCESS_KEY"])
    monkeypatch.setenv("CNSDATA_STORE_CONNECT_S", "1")
    assert main(["inspect", built, "--storage-option", "endpoint_url=http://127.0.0.1:9"]) == 2
    line = one_line_error(capsys)
    assert built in line and "did not answer" in line and "http://127.0.0.1:9" in line
    assert store_bytes(built) == local_bytes(tiny_dataset)  # nothing written was lost or changed


@pytest.mark.slow
@pytest.mark.ray
def test_ray_engine_writes_the_same_bytes_into_the_store(s3, tiny_dataset):
    pytest.importorskip("ray")
    url = s3.url("ray")
    assert main(generate_cmd(url, "--workers", "2", "--engine", "ray")) == 0
    assert store_bytes(url) == local_bytes(tiny_dataset)
