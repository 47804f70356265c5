"""The loader's lean MCAP reader agrees with the mcap library's reading (cnsdata.shards), and a
damaged file is either an error naming it or, where the damage misses the data, the same
samples: never different ones."""

import numpy as np
import pytest

from cnsdata.errors import ShardError
from cnsdata.geometry import Intrinsics
from cnsdata.shards import Sample, ShardWriter, encode_image, iter_raw_groups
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


def test_flipped_bytes_are_errors_or_harmless(shard, tmp_path):
    data = shard.read_bytes()
    truth = read_pairs(shard)
    rng = np.random.default_rng(1)
    errors = 0
    for k, at in enumerate(rng.choice(len(data), 60, replace=False)):
        bad = tmp_path / f"flip{k}.mcap"
        damaged = bytearray(data)
        damaged[at] ^= 0x5A
        bad.write_bytes(bytes(damaged))
        try:
            got = read_pairs(bad)
        except ShardError as exc:
            assert str(bad) in str(exc)
            errors += 1
        else:
            assert got == truth, f"byte {at} changed the samples silently"
    assert errors > 10


def test_records_only(shard):
    ref = reference(shard)
    found, count = read_pairs(shard, images=False)
    assert count == 7 and [found[i][0] for i in range(count)] == [r for r, _ in ref]
    assert all(found[i][1] == (None, None) for i in range(count))
