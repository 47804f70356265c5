"""Streaming loader: a run resumed mid-epoch (once or twice, 0 or 2 workers) gets exactly
the samples an uninterrupted run would have, with the same augmentations; a manifest that
grows while training runs is picked up at the next epoch boundary, and only listed shards
are ever read."""

import hashlib
import io
import shutil

import pytest
import torch

from livedata import withhold_last_shard
from cnsdata.dataset.manifest import add_shard, read_manifest, write_manifest
from cnsdata.dataset.shards import read_shard
from cnstrain.data import AugmentConfig, LoaderConfig, ShardStream, StreamLoader


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset  # conftest.py: 4 shards of 8 samples, 2 a scene


def config(root):
    aug = AugmentConfig(noise_std=3.0, blur_prob=0.5)
    return LoaderConfig((str(root),), batch_size=3, seed=11, image_size=(48, 40), augment=aug, window_shards=2)


def record(batch):
    """What a batch is: its samples, epoch, and a digest of the pixels the model sees."""
    pixels = hashlib.sha256(batch["current"].numpy().tobytes() + batch["desired"].numpy().tobytes()).hexdigest()
    return batch["epoch"], tuple(batch["sample_id"]), tuple(batch["position"].tolist()), pixels


def roundtrip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def take(loader, n):
    out = []
    for batch in loader:
        out.append(record(batch))
        if len(out) == n:
            break
    return out


@pytest.mark.parametrize("workers", [(0, 0, 0), (2, 2, 2), (0, 2, 0)])  # per leg of the run
def test_resume_twice_in_one_epoch_gives_the_remainder(dataset, workers):
    cfg = config(dataset)
    reference_stream = ShardStream(cfg, "train")
    reference = [record(b) for _ in range(2) for b in StreamLoader(reference_stream)]
    per_epoch = reference_stream.batches_left()  # batches of epoch 2, same length as 0 and 1
    assert per_epoch >= 5 and len(reference) == 2 * per_epoch

    got, state = [], None
    # a killed run after 2 batches, another after 2 more in the same epoch, then the rest
    for stop_after, leg_workers in zip((2, 2, None), workers):
        loader = StreamLoader(ShardStream(cfg, "train"), num_workers=leg_workers)
        if state is not None:
            loader.load_state_dict(roundtrip(state))
        if stop_after is None:
            while loader.epoch < 2:
                got += [record(b) for b in loader]
        else:
            got += take(loader, stop_after)
        state = loader.state_dict()
    assert got == reference


def test_state_after_an_epoch_resumes_at_the_next(dataset):
    cfg = config(dataset)
    ref_stream = ShardStream(cfg, "train")
    reference = [[record(b) for b in StreamLoader(ref_stream)] for _ in range(2)]
    first = StreamLoader(ShardStream(cfg, "train"))
    assert [record(b) for b in first] == reference[0]
    state = first.state_dict()
    assert state["epoch"] == 1 and state["position"] == 0
    resumed = StreamLoader(ShardStream(cfg, "train"))
    resumed.load_state_dict(roundtrip(state))
    assert [record(b) for b in resumed] == reference[1]


def test_state_is_small_and_refuses_another_seed(dataset):
    loader = StreamLoader(ShardStream(config(dataset), "train"))
    take(loader, 1)
    state = loader.state_dict()
    assert state["epoch"] == 0 and state["position"] == 3
    assert len(repr(state)) < 2000
    other = StreamLoader(ShardStream(LoaderConfig((str(dataset),), seed=12), "train"))
    with pytest.raises(Exception, match="seed"):
        other.load_state_dict(state)


def test_growing_manifest_joins_at_the_epoch_boundary(dataset, tmp_path):
    live = tmp_path / "live"
    shutil.copytree(dataset, live)
    full = read_manifest(live)
    first, late = full.shards[:3], full.shards[3]
    full.shards = first
    write_manifest(live, full)
    (live / "shards" / "shard-99999.mcap.partial").write_bytes(b"not finished")  # never read
    (live / "shards" / "shard-77777.mcap").write_bytes(b"not listed")  # never read
    ids = {e.name: [s.sample_id for s in read_shard(live / "shards" / e.name, decode_images=False)] for e in first + [late]}

    loader = StreamLoader(ShardStream(LoaderConfig((str(live),), batch_size=4, seed=3), None), num_workers=0)
    epoch0 = []
    for batch in loader:
        epoch0 += batch["sample_id"]
        if len(epoch0) == 8:
            add_shard(live, late)  # a DAgger collector finishes a shard mid-epoch
    assert sorted(epoch0) == sorted(i for e in first for i in ids[e.name])
    epoch1 = [i for batch in loader for i in batch["sample_id"]]
    assert sorted(epoch1) == sorted(i for v in ids.values() for i in v)


def test_resume_rebuilds_the_checkpointed_epoch_not_the_grown_one(dataset, tmp_path):
    live = tmp_path / "live"
    late = withhold_last_shard(dataset, live)
    cfg = LoaderConfig((str(live),), batch_size=4, seed=4)
    reference = [b["sample_id"] for b in StreamLoader(ShardStream(cfg, None))]
    loader = StreamLoader(ShardStream(cfg, None))
    it = iter(loader)
    got = [next(it)["sample_id"], next(it)["sample_id"]]
    state = loader.state_dict()
    add_shard(live, late)
    resumed = StreamLoader(ShardStream(cfg, None), num_workers=2)
    resumed.load_state_dict(state)
    got += [b["sample_id"] for b in resumed]
    assert got == reference
    assert resumed.epoch == 1 and len(resumed.stream.snapshot.shards[0]) == 4  # the next epoch sees all


def test_state_refuses_a_changed_order(dataset):
    import dataclasses

    loader = StreamLoader(ShardStream(config(dataset), "train"))
    take(loader, 1)
    state = loader.state_dict()
    for change in ({"window_shards": 3}, {"shuffle": False}, {"split": "val"}):
        split = change.pop("split", "train")
        other = StreamLoader(ShardStream(dataclasses.replace(config(dataset), **change), split))
        with pytest.raises(Exception, match="saved with"):
            other.load_state_dict(state)
