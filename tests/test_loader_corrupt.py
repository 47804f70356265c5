"""Streaming loader: a corrupt shard is an error naming it (one line, also from workers), or,
with skip_corrupt, a warning, counters, and exactly the other shards' samples."""

import shutil

import pytest

from cnsdata.errors import ShardError
from cnsdata.generate import generate
from cnsdata.recipe import load_data_recipe
from cnsdata.shards import read_shard
from cnstrain.data import LoaderConfig, ShardStream, StreamLoader


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("loader-corrupt") / "ds"
    overrides = {"output": {"num_shards": 3, "samples_per_shard": 8, "samples_per_scene": 2}}
    generate(load_data_recipe("recipes/data/tiny.toml", overrides), out, progress=False)
    return out


def corrupted(dataset, tmp_path, how):
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    bad = root / "shards" / "shard-00001.mcap"
    data = bytearray(bad.read_bytes())
    if how == "flip":  # a flipped byte in the middle of the chunk data: caught by the chunk CRC
        data[len(data) // 3] ^= 0xFF
    else:
        data = data[: len(data) // 2]
    bad.write_bytes(bytes(data))
    good = [s.sample_id for k in (0, 2) for s in read_shard(root / "shards" / f"shard-0000{k}.mcap", decode_images=False)]
    return root, bad, good


@pytest.mark.parametrize("how,workers,split", [("flip", 0, None), ("truncate", 2, None), ("flip", 0, "train")])
def test_corrupt_shard_fails_naming_it(dataset, tmp_path, how, workers, split):
    root, bad, _ = corrupted(dataset, tmp_path, how)
    with pytest.raises(ShardError) as err:
        for _ in StreamLoader(ShardStream(LoaderConfig((str(root),), batch_size=4), split), num_workers=workers):
            pass
    message = str(err.value)
    assert str(bad) in message and "\n" not in message


@pytest.mark.parametrize("workers,split", [(0, None), (2, None), (0, "train")])
def test_skip_corrupt_warns_counts_and_keeps_the_rest(dataset, tmp_path, workers, split):
    root, bad, good = corrupted(dataset, tmp_path, "flip")
    if split is not None:
        good = [s.sample_id for k in (0, 2) for s in read_shard(root / "shards" / f"shard-0000{k}.mcap", decode_images=False) if s.split == split]
    with pytest.warns(RuntimeWarning, match="shard-00001.mcap"):  # once, when first met
        loader = StreamLoader(ShardStream(LoaderConfig((str(root),), batch_size=4, skip_corrupt=True), split), num_workers=workers)
        seen = [i for b in loader for i in b["sample_id"]]
    assert sorted(seen) == sorted(good)
    assert loader.stats["corrupt_shards"] == 1 and loader.stats["skipped_samples"] == 8
