"""What the tests share: the tiny datasets several files read, each generated once a session,
the texture cache of the tests that render, the S3-compatible server of the store tests, and
tests/ on sys.path for the helper modules (netconfig, livedata, s3server).

The folders mirror the code's layers (docs/architecture.md): base, geometry, sim, dataset,
interop, loader, model, train, evaluate, chain, cli.

The shared datasets are read-only: a test that changes one works on a copy
(``shutil.copytree`` into its tmp_path); the session checks at its end that each is unchanged.
"""

import hashlib
import os
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))  # netconfig, livedata, s3server

TINY = ROOT / "recipes" / "data" / "tiny.toml"


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _shared_dataset(tmp_path_factory, name: str, overrides: dict):
    """Generate tiny.toml with ``overrides``; yield its directory; check it was not changed."""
    from cnsdata.dataset.generate import generate
    from cnsdata.dataset.recipe import load_data_recipe

    d = tmp_path_factory.mktemp(name) / "ds"
    generate(load_data_recipe(TINY, overrides), d, progress=False)
    before = _digest(d)
    yield d
    assert _digest(d) == before, f"a test changed the shared dataset {name} (copy it first)"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """tiny.toml (64 px) in 4 shards of 8 samples, 2 samples a scene: the loader tests' and
    inspect's dataset. Read-only."""
    yield from _shared_dataset(tmp_path_factory, "tiny",
                               {"output": {"num_shards": 4, "samples_per_shard": 8, "samples_per_scene": 2}})


@pytest.fixture(scope="session")
def tiny32_dataset(tmp_path_factory):
    """tiny.toml at 32 px (the size of netconfig's test network) in 2 shards of 8 samples, 4 a
    scene, with val scenes: the training, ablation and DAgger tests' offline data. Read-only."""
    yield from _shared_dataset(tmp_path_factory, "tiny32",
                               {"output": {"num_shards": 2, "samples_per_shard": 8, "samples_per_scene": 4},
                                "camera": {"width": 32, "height": 32}})


@pytest.fixture
def shared_cache(tmp_path_factory, monkeypatch):
    """A texture/catalog cache of the session's own (``CNSDATA_CACHE``), shared by its tests:
    ``pytestmark = pytest.mark.usefixtures("shared_cache")``."""
    monkeypatch.setenv("CNSDATA_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """The session's S3-compatible server (tests/s3server.py: SeaweedFS on loopback ports),
    with its credentials and endpoint in the environment (AWS_ACCESS_KEY_ID, ..., the standard
    way) for the rest of the session. Without the store extra the tests that take it skip,
    saying why; under ``make test`` (CNSV2_REQUIRE_STORE_TESTS=1) that is a failure instead."""
    from s3server import REQUIRE_ENV, S3Server, missing_requirements

    why = missing_requirements()
    if why:
        if os.environ.get(REQUIRE_ENV):
            pytest.fail(why)
        pytest.skip(why)
    server = S3Server(tmp_path_factory.mktemp("s3"))
    server.start()
    env = pytest.MonkeyPatch()
    for key, value in server.env().items():
        env.setenv(key, value)
    try:
        yield server
    finally:
        env.undo()
        server.close()

