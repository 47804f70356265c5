"""Streaming loader: each epoch is exactly the dataset, orders differ by epoch and replay by
seed, ranks and workers partition the samples, mixing follows the weights."""

import cv2
import numpy as np
import pytest

from cnsdata.dataset.shards import read_shard
from cnstrain.data import LoaderConfig, ShardStream, StreamLoader
from cnstrain.data.order import apportion, slot_blocks


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    out = tiny_dataset
    truth = [s for f in sorted((out / "shards").glob("*.mcap")) for s in read_shard(f, decode_images=False)]
    return out, truth


def ids_of(truth, split=None):
    return sorted(s.sample_id for s in truth if split is None or s.split == split)


def run_epoch(stream, workers=0):
    """Batches of one epoch as lists of sample ids."""
    return [b["sample_id"] for b in StreamLoader(stream, num_workers=workers)]


def flat(batches):
    return [i for b in batches for i in b]


def test_epoch_is_exactly_the_split(dataset):
    root, truth = dataset
    for split in ("train", "val", None):
        stream = ShardStream(LoaderConfig((str(root),), batch_size=5), split)
        for epoch in range(2):
            seen = flat(run_epoch(stream))
            assert len(seen) == len(set(seen)), "a sample repeated within an epoch"
            assert sorted(seen) == ids_of(truth, split)
        assert stream.epoch == 2


def test_orders_differ_by_epoch_and_replay_by_seed(dataset):
    root, _ = dataset
    cfg = LoaderConfig((str(root),), batch_size=4, seed=7)
    a, b = ShardStream(cfg, None), ShardStream(cfg, None)
    a_epochs = [flat(run_epoch(a)) for _ in range(3)]
    b_epochs = [flat(run_epoch(b)) for _ in range(3)]
    assert a_epochs == b_epochs
    assert len({tuple(e) for e in a_epochs}) == 3
    other = flat(run_epoch(ShardStream(LoaderConfig((str(root),), batch_size=4, seed=8), None)))
    assert other != a_epochs[0] and sorted(other) == sorted(a_epochs[0])


def test_unshuffled_order_is_file_order(dataset):
    root, truth = dataset
    seen = flat(run_epoch(ShardStream(LoaderConfig((str(root),), batch_size=3, shuffle=False), None)))
    assert seen == [s.sample_id for s in truth]


def test_batch_holds_decoded_images_and_labels(dataset):
    root, truth = dataset
    by_id = {s.sample_id: s for s in truth}
    batch = next(iter(StreamLoader(ShardStream(LoaderConfig((str(root),), batch_size=4), "train"))))
    assert batch["current"].dtype.is_floating_point is False and tuple(batch["current"].shape) == (4, 3, 64, 64)
    for i, sid in enumerate(batch["sample_id"]):
        s = by_id[sid]
        for key, data in (("current", s.current_image), ("desired", s.desired_image)):
            # against OpenCV's decoder: the loader's png path is the project's own
            ref = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].transpose(2, 0, 1)
            np.testing.assert_array_equal(batch[key][i].numpy(), ref)
        np.testing.assert_allclose(batch["label"][i].numpy(), s.label, rtol=1e-6)
        np.testing.assert_allclose(batch["K"][i].numpy(), s.K.K, rtol=1e-6)
        assert batch["d_star"][i].item() == pytest.approx(s.d_star, rel=1e-6)
        assert batch["index"][i].item() == s.index and batch["split"][i] == "train"


@pytest.mark.filterwarnings("ignore:This DataLoader will create")  # 3 workers on 2 cores
@pytest.mark.parametrize("workers", [2, 3])
def test_workers_give_the_same_batches(dataset, workers):
    root, _ = dataset
    cfg = LoaderConfig((str(root),), batch_size=3, seed=3)  # 32 samples: 11 batches, uneven over workers
    assert run_epoch(ShardStream(cfg, None), workers=workers) == run_epoch(ShardStream(cfg, None), workers=0)


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_partition_with_the_tail_dropped(dataset, world):
    root, truth = dataset
    cfg = LoaderConfig((str(root),), batch_size=4, seed=1)
    per_rank = [flat(run_epoch(ShardStream(cfg, None, rank=r, world_size=world))) for r in range(world)]
    n = len(truth)
    assert all(len(p) == n // world for p in per_rank)
    union = [i for p in per_rank for i in p]
    assert len(set(union)) == len(union) == (n // world) * world
    assert set(union) <= set(ids_of(truth))


def test_global_batch_is_the_same_for_any_world_size(dataset):
    root, _ = dataset
    single = run_epoch(ShardStream(LoaderConfig((str(root),), batch_size=4, seed=5), None))
    two = [run_epoch(ShardStream(LoaderConfig((str(root),), batch_size=2, seed=5), None, rank=r, world_size=2)) for r in range(2)]
    assert [sorted(a + b) for a, b in zip(*two)] == [sorted(b) for b in single]


def test_ranks_with_workers_match_ranks_without(dataset):
    root, _ = dataset
    cfg = LoaderConfig((str(root),), batch_size=2, seed=2)
    assert run_epoch(ShardStream(cfg, None, rank=1, world_size=2), workers=2) == run_epoch(
        ShardStream(cfg, None, rank=1, world_size=2), workers=0
    )


def test_mixing_follows_the_weights(dataset):
    root, truth = dataset
    n = len(truth)
    cfg = LoaderConfig((str(root), str(root)), weights=(3.0, 1.0), epoch_samples=2 * n, batch_size=8)
    stream = ShardStream(cfg, None)
    for _ in range(2):
        batches = list(StreamLoader(stream))
        sources = np.concatenate([b["source"].numpy() for b in batches])
        assert len(sources) == 2 * n
        assert (sources == 0).sum() == 3 * n // 2 and (sources == 1).sum() == n // 2
        ids0 = [i for b in batches for i, s in zip(b["sample_id"], b["source"].tolist()) if s == 0]
        counts = np.unique(ids0, return_counts=True)[1]  # 1.5 passes: every sample once or twice
        assert len(counts) == n and set(counts) <= {1, 2}
        ids1 = [i for b in batches for i, s in zip(b["sample_id"], b["source"].tolist()) if s == 1]
        assert len(set(ids1)) == len(ids1) == n // 2  # half a pass: no repeats


def test_apportion_and_blocks():
    assert apportion(10, np.array([1.0, 1.0, 1.0])).tolist() == [4, 3, 3]
    assert apportion(7, np.array([0.0, 2.0])).tolist() == [0, 7]
    for start, end, B, W in [(0, 10, 3, 2), (4, 10, 3, 3), (5, 5, 2, 2), (1, 17, 4, 1)]:
        got = sorted(p for w in range(W) for a, b in slot_blocks(start, end, B, w, W) for p in range(a, b))
        assert got == list(range(start, end))


def test_slot_positions_invert_the_blocks():
    from cnstrain.data.order import local_to_global, slot_positions

    for start, end, B, W, R, r in [(0, 10, 3, 2, 1, 0), (4, 11, 2, 3, 3, 2), (1, 17, 4, 1, 2, 1)]:
        for w in range(W):
            want = [int(g) for a, b in slot_blocks(start, end, B, w, W) for g in local_to_global(np.arange(a, b), r, R)]
            got = [int(g) for lo in range(0, 40, 7) for g in slot_positions(lo, lo + 7, start, end, B, w, W, r, R)]
            assert got == want
