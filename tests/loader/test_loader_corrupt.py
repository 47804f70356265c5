"""Streaming loader: a corrupt shard is an error naming it (one line, also from workers), or,
with skip_corrupt, a warning, counters, and exactly the other shards' samples."""

import shutil

import pytest

from cnsdata.dataset.shards import read_shard
from cnsdata.errors import ShardError
from cnstrain.data import LoaderConfig, ShardStream, StreamLoader


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset  # conftest.py: 4 shards of 8 samples, 2 a scene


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
    good = [s.sample_id for p in sorted((root / "shards").glob("*.mcap")) if p != bad for s in read_shard(p, decode_images=False)]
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
        good = [s.sample_id for p in sorted((root / "shards").glob("*.mcap")) if p != bad
                for s in read_shard(p, decode_images=False) if s.split == split]
    with pytest.warns(RuntimeWarning, match="shard-00001.mcap"):  # once, when first met
        loader = StreamLoader(ShardStream(LoaderConfig((str(root),), batch_size=4, skip_corrupt=True), split), num_workers=workers)
        seen = [i for b in loader for i in b["sample_id"]]
    assert sorted(seen) == sorted(good)
    assert loader.stats["corrupt_shards"] == 1 and loader.stats["skipped_samples"] == 8


@pytest.fixture(scope="module")
def undecodable(tmp_path_factory):
    """A shard whose CRCs are fine but whose sample 2 carries an image that does not decode."""
    import numpy as np

    from cnsdata.dataset.manifest import Manifest, ShardEntry, add_shard
    from cnsdata.dataset.shards import Sample, ShardWriter, encode_image
    from cnsdata.geometry import Intrinsics

    root = tmp_path_factory.mktemp("loader-undecodable") / "ds"
    K = Intrinsics.canonical(16)
    png = encode_image(np.zeros((16, 16, 3), np.uint8), "png")
    with ShardWriter(root / "shards" / "shard-00000.mcap", {"recipe_hash": "x"}) as w:
        for i in range(5):
            w.add_scene("sc", {"scene_id": "sc"})
            w.add(
                Sample(
                    index=i, sample_id=f"s{i}", scene_id="sc", split="train", d_star=1.0, label=np.zeros(6),
                    T_world_des=np.eye(4), T_world_cur=np.eye(4), K=K, codec="png",
                    desired_image=png, current_image=b"not a png" if i == 2 else png,
                )
            )
    add_shard(root, ShardEntry("shard-00000.mcap", 5, w.sha256, 0), Manifest("offline", {}, "x", {}, "x", "x"))
    return root


def test_undecodable_image_fails_or_is_skipped_alone(undecodable):
    with pytest.raises(ShardError, match="shard-00000.mcap.*sample 2"):
        for _ in StreamLoader(ShardStream(LoaderConfig((str(undecodable),), batch_size=2), None)):
            pass
    loader = StreamLoader(ShardStream(LoaderConfig((str(undecodable),), batch_size=2, skip_corrupt=True), None), num_workers=2)
    with pytest.warns(RuntimeWarning, match="sample 2"):
        seen = [i for b in loader for i in b["sample_id"]]
    assert sorted(seen) == ["s0", "s1", "s3", "s4"]
    assert loader.stats["bad_samples"] == 1 and loader.stats["corrupt_shards"] == 0
