"""cnsdata.storage and cnsdata.objectcache against a real S3-compatible server (SeaweedFS):
whole objects, compare-and-swap under concurrent writers, ranged downloads checked by sha256,
the bounded cache, and one-line errors naming the URL. Plus what needs no server: locations,
options, and a URL without the store extra."""

import hashlib
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from cnsdata.errors import ShardError, UserError
from cnsdata.objectcache import ObjectCache
from cnsdata.storage import LocalRoot, StoreRoot, is_url, open_root, parse_storage_options

ROOT = Path(__file__).resolve().parents[2]


def test_locations_and_options():
    assert is_url("s3://b/p") and is_url("gs://b/p") and not is_url("data/tiny") and not is_url("file:///tmp/x")
    assert not is_url(Path("s3://b/p"))  # a Path has folded the //: only strings are URLs
    assert isinstance(open_root("data/tiny"), LocalRoot) and open_root("file:///tmp/x").path == Path("/tmp/x")
    r = open_root("s3://bucket/a/b/", {"endpoint_url": "http://h:1"})
    assert isinstance(r, StoreRoot) and r.url == "s3://bucket/a/b" and r.key("dataset.json") == "bucket/a/b/dataset.json"
    assert parse_storage_options(["endpoint_url=http://h:8333", "anon=true", "client_kwargs.region_name=eu"]) == {
        "endpoint_url": "http://h:8333", "anon": True, "client_kwargs": {"region_name": "eu"}}
    with pytest.raises(UserError, match="KEY=VALUE"):
        parse_storage_options(["endpoint_url"])
    with pytest.raises(UserError, match="needs a bucket"):
        open_root("s3://")


def test_a_url_without_the_store_extra_is_one_line_naming_it(tmp_path):
    """fsspec made unimportable: a URL location ends in one line naming the extra, exit 2."""
    code = textwrap.dedent("""
        import importlib.abc, sys
        class Blocked(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("fsspec", "s3fs"):
                    raise ImportError(f"No module named {name!r}")
        sys.meta_path.insert(0, Blocked())
        from cnsdata.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    out = subprocess.run([sys.executable, "-c", code, "validate", "s3://bucket/ds"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "s3://bucket/ds" in lines[0] and "cnsv2-pipeline[store]" in lines[0], out.stderr


def test_objects_round_trip_whole_and_in_ranged_parts(s3, tmp_path, monkeypatch):
    import cnsdata.storage as storage

    root = open_root(s3.url("objects"))
    data = bytes(range(256)) * 1000  # 256 kB
    root.write_bytes("a/blob", data)
    assert root.exists("a/blob") and not root.exists("a/none")
    assert root.read_bytes("a/blob") == data and root.list_files("a") == {"blob": len(data)} and root.list_files("b") == {}
    monkeypatch.setattr(storage, "PART_BYTES", 10_000)  # 26 ranged requests, 4 at a time
    sha = hashlib.sha256(data).hexdigest()
    assert root.fetch("a/blob", tmp_path / "copy", sha) == sha and (tmp_path / "copy").read_bytes() == data
    with pytest.raises(ShardError, match="differs from the manifest"):
        root.fetch("a/blob", tmp_path / "bad", "0" * 64)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(FileNotFoundError, match="a/none"):
        root.read_bytes("a/none")
    root.delete("a/blob")
    assert not root.exists("a/blob")


def test_compare_and_swap_loses_no_update_under_concurrent_writers(s3):
    """Five threads append to one object by read-modify-write: every append survives (a plain
    overwrite would lose some), and a conditional create happens once."""
    root = open_root(s3.url("cas"))
    n, per = 5, 4

    def writer(i):
        for j in range(per):
            root.update("log", lambda old: (old or b"") + f"{i}.{j};".encode())

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    items = root.read_bytes("log").decode().strip(";").split(";")
    assert sorted(items) == sorted(f"{i}.{j}" for i in range(n) for j in range(per))
    for i in range(n):  # each writer's appends in its own order
        mine = [x for x in items if x.startswith(f"{i}.")]
        assert mine == [f"{i}.{j}" for j in range(per)]
    created = [root.update("once", lambda old, k=k: f"{k}".encode() if old is None else None) for k in range(3)]
    assert created == [b"0", b"0", b"0"]


def test_a_store_root_travels_to_a_spawned_process(s3):
    """What process pools and Ray do with a root: pickle it, and use it in a fresh process
    (its own client, the storage options and the "has answered" state kept)."""
    import multiprocessing as mp

    root = open_root(s3.url("pickled"), {"endpoint_url": s3.endpoint})
    root.write_bytes("x", b"from the parent")
    with mp.get_context("spawn").Pool(1) as pool:
        got, options, reached = pool.apply(_read_in_child, (root,))
    assert (got, options, reached) == (b"from the parent", {"endpoint_url": s3.endpoint}, True)


def _read_in_child(root):
    reached = root.reached
    return root.read_bytes("x"), root.options, reached


def test_cache_downloads_once_verifies_and_stays_under_its_size(s3, tmp_path):
    root = open_root(s3.url("cache"))
    blobs = {f"o{i}": bytes([i]) * 100_000 for i in range(5)}
    for name, data in blobs.items():
        root.write_bytes(name, data)
    sha = {name: hashlib.sha256(d).hexdigest() for name, d in blobs.items()}
    cache = ObjectCache(tmp_path / "c", max_bytes=250_000)  # room for two
    for name in blobs:
        with cache.open(root, name, sha[name]) as f:
            assert f.read() == blobs[name]
        assert cache.size() <= 250_000
    assert cache.downloads == 5
    with cache.open(root, "o4", sha["o4"]) as f:  # the most recent is kept: no download
        assert f.read() == blobs["o4"]
    assert cache.downloads == 5
    with cache.open(root, "o0", sha["o0"]) as f:  # evicted long ago: downloaded again
        assert f.read() == blobs["o0"]
    assert cache.downloads == 6
    with pytest.raises(ShardError, match="differs from the manifest"):  # a damaged object is never cached
        cache.open(root, "o1", sha["o2"])
    assert not cache.entry(sha["o2"]).exists() or cache.entry(sha["o2"]).read_bytes() == blobs["o2"]
    with pytest.raises(ShardError, match="missing"):
        cache.open(root, "gone", "a" * 64)


def test_bad_bucket_key_and_endpoint_are_one_line_naming_the_url(s3, monkeypatch):
    with pytest.raises(UserError, match=r"^s3://no-such-bucket/ds/dataset.json: bucket 'no-such-bucket' does not exist"):
        open_root("s3://no-such-bucket/ds").read_bytes("dataset.json")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
    with pytest.raises(UserError, match=r"^s3://cnsv2-test/x/dataset.json: access denied"):
        open_root("s3://cnsv2-test/x").read_bytes("dataset.json")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", s3.env()["AWS_SECRET_ACCESS_KEY"])
    monkeypatch.setenv("CNSDATA_STORE_CONNECT_S", "1")
    closed = open_root("s3://cnsv2-test/x", {"endpoint_url": "http://127.0.0.1:9"})  # nothing listens on port 9
    with pytest.raises(UserError, match=r"^s3://cnsv2-test/x/dataset.json: cannot read the object: the store at http://127.0.0.1:9 did not answer"):
        closed.read_bytes("dataset.json")
