"""The loader's lean MCAP reader agrees with the mcap library's reading (cnsdata.dataset.shards), and a
damaged file is either an error naming it or, where the damage misses the data, the same
samples: never different ones."""

import numpy as np
import pytest

from cnsdata.dataset.shards import Sample, ShardWriter, encode_image, iter_raw_groups
from cnsdata.errors import ShardError
from cnsdata.geometry import Intrinsics
from cnstrain.data.mcap_read import read_pairs


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap-read") / "s.mcap"
    rng = np.random.default_rng(0)
    K = Intrinsics.canonical(16)
    with ShardWriter(path, {"recipe_hash": "x"}, chunk_size=3000) as w:  # several chunks
        for i in range(7):
            imgs = [encode_image(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), "png") for _ in range(2)]
            w.add_scene("sc", {"scene_id": "sc"})
            w.add(
                Sample(
                    index=100 + i, sample_id=f"s{i}", scene_id="sc", split="train" if i % 3 else "val",
                    d_star=0.5 + i, label=rng.normal(size=6), T_world_des=np.eye(4), T_world_cur=np.eye(4), K=K,
                    codec="png", desired_image=imgs[0], current_image=imgs[1],
                    current_depth=rng.uniform(size=(16, 16)).astype(np.float32) if i % 2 else None,
                    objects={"object_0": np.eye(4)},
                )
            )
    return path


def reference(path):
    return [(rec, (m["/current/image"], m["/desired/image"])) for rec, m, _ in iter_raw_groups(path, validate_crcs=True)]


def test_agrees_with_the_mcap_library(shard):
    ref = reference(shard)
    found, count = read_pairs(shard)
    assert count == len(ref) == 7
    assert [found[i] for i in range(count)] == ref
    some, count = read_pairs(shard, want={0, 4, 6})
    assert count == 7 and sorted(some) == [0, 4, 6] and all(some[i] == ref[i] for i in some)


def test_truncated_file_is_an_error_naming_it(shard, tmp_path):
    data = shard.read_bytes()
    for cut in (4, 100, len(data) // 3, len(data) // 2):
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        with pytest.raises(ShardError, match=str(bad)):
            read_pairs(bad)


def flip_bytes(path, tmp_path, count, seed, want=None) -> int:
    """Flip single bytes of ``path`` one at a time; each read is an error naming the file or
    the same samples as the intact file. Returns how many were errors."""
    data = path.read_bytes()
    truth = read_pairs(path, want)
    errors = 0
    for k, at in enumerate(np.random.default_rng(seed).choice(len(data), count, replace=False)):
        bad = tmp_path / f"flip{k}.mcap"
        damaged = bytearray(data)
        damaged[at] ^= 0x5A
        bad.write_bytes(bytes(damaged))
        try:
            got = read_pairs(bad, want)
        except ShardError as exc:
            assert str(bad) in str(exc)
            errors += 1
        else:
            assert got == truth, f"byte {at} changed the samples silently"
    return errors


def test_flipped_bytes_are_errors_or_harmless(shard, tmp_path):
    assert flip_bytes(shard, tmp_path, 60, seed=1) > 10


def test_records_only(shard):
    ref = reference(shard)
    found, count = read_pairs(shard, images=False)
    assert count == 7 and [found[i][0] for i in range(count)] == [r for r, _ in ref]
    assert all(found[i][1] == (None, None) for i in range(count))


def _write(path, n, per_sample_chunks=True, seed=0):
    rng = np.random.default_rng(seed)
    K = Intrinsics.canonical(16)
    with ShardWriter(path, {"recipe_hash": "x"}, **({} if per_sample_chunks else {"chunk_size": 3000})) as w:
        if not per_sample_chunks:  # chunks cut by size only, across samples (older shards)
            w._writer.flush = lambda: None
        for i in range(n):
            imgs = [encode_image(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), "png") for _ in range(2)]
            w.add(Sample(index=50 + i, sample_id=f"s{i}", scene_id="sc", split="train", d_star=1.0,
                         label=rng.normal(size=6), T_world_des=np.eye(4), T_world_cur=np.eye(4), K=K, codec="png",
                         desired_image=imgs[0], current_image=imgs[1], objects={"object_0": np.eye(4)}))
    return path


@pytest.mark.parametrize("per_sample_chunks", [True, False])
def test_a_subset_reads_as_from_the_whole_file_and_skips_other_chunks(tmp_path, monkeypatch, per_sample_chunks):
    import cnstrain.data.mcap_read as mr

    path = _write(tmp_path / "s.mcap", 12, per_sample_chunks)
    ref = reference(path)
    calls = []
    real = mr._decompress
    monkeypatch.setattr(mr, "_decompress", lambda *a: calls.append(1) or real(*a))
    whole, count = read_pairs(path)
    chunks = len(calls)
    assert count == 12 and [whole[i] for i in range(12)] == ref
    if per_sample_chunks:
        assert chunks == 12  # one chunk per sample
    rng = np.random.default_rng(2)
    for _ in range(20):
        want = set(rng.choice(12, int(rng.integers(1, 12)), replace=False).tolist())
        calls.clear()
        some, count = read_pairs(path, want)
        assert count == 12 and sorted(some) == sorted(want) and all(some[i] == ref[i] for i in want)
        assert len(calls) <= chunks
        if per_sample_chunks:
            assert len(calls) == len(want)  # only the wanted samples' chunks are decompressed


def test_flipped_bytes_in_a_subset_read_are_errors_or_harmless(tmp_path):
    assert flip_bytes(_write(tmp_path / "s.mcap", 8), tmp_path, 80, seed=3, want={1, 4, 5}) > 5
