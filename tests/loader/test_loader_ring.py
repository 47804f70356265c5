"""Workers' reused shared-memory buffers: a buffer is refilled only once nothing in the main
process can read it, and batches kept by the consumer stay intact."""

import numpy as np
import pytest
import torch

from cnstrain.data import LoaderConfig, ShardStream, StreamLoader
from cnstrain.data.ring import SLOTS, BufferRing, WorkerBuffers


def test_a_slot_is_freed_only_after_every_view_is_gone():
    """Main-process side: the received batch (its own mapping of the segment, here a plain
    tensor) frees its slot once neither it nor a slice of it is alive."""
    ring = BufferRing(1)
    ring.table[0, 2] = 1  # the worker filled slot 2
    images = torch.zeros((2, 1, 3, 4, 4), dtype=torch.uint8)
    batch = {"current": images[0], "desired": images[1], "ring_slot": (0, 2)}
    ring.received(batch)
    assert "ring_slot" not in batch and int(ring.table[0, 2]) == 1
    view = batch["desired"][0, 1:]  # a slice outlives the batch
    del batch, images
    ring.received({"current": torch.zeros(1)})  # a batch without a slot: only frees dead ones
    assert int(ring.table[0, 2]) == 1, "freed while a view still reads the buffer"
    del view
    ring.received({"current": torch.zeros(1)})
    assert int(ring.table[0, 2]) == 0 and ring.slotted == 1


def test_a_worker_refills_only_free_slots():
    ring = BufferRing(1)
    mine = WorkerBuffers(ring.table[0], 0)
    first, slot = mine.take(96)
    assert slot == (0, 0) and int(ring.table[0, 0]) == 1 and first.is_shared()
    second, slot2 = mine.take(96)
    assert slot2 == (0, 1) and second.data_ptr() != first.data_ptr(), "a busy slot was handed out again"
    ring.table[0, 0] = 0  # the main process freed slot 0
    again, slot3 = mine.take(96)
    assert slot3 == (0, 0) and again.data_ptr() == first.data_ptr()


def test_all_slots_busy_gives_a_fresh_buffer():
    ring = BufferRing(2)
    mine = WorkerBuffers(ring.table[1], 1)
    held = [mine.take(64) for _ in range(SLOTS)]
    assert [s for _t, s in held] == [(1, k) for k in range(SLOTS)]
    fresh, slot = mine.take(64)
    assert slot is None and all(fresh.data_ptr() != t.data_ptr() for t, _s in held)
    assert int(ring.table[0].sum()) == 0  # the other worker's row is untouched


def test_a_larger_batch_gets_a_larger_buffer():
    ring = BufferRing(1)
    mine = WorkerBuffers(ring.table[0], 0)
    small, _ = mine.take(10)
    ring.table[0, 0] = 0
    big, slot = mine.take(1000)
    assert slot == (0, 0) and big.numel() == 1000


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset  # conftest.py: 4 shards of 8 samples, 2 a scene


@pytest.mark.parametrize("workers", [1, 2])
def test_kept_batches_stay_intact(dataset, workers):
    """The consumer keeps every batch (more than the slots) and views of some: each still
    holds its own samples at the end, equal to an in-process epoch's."""
    cfg = LoaderConfig((str(dataset),), batch_size=2, seed=4)
    reference = {sid: (b["current"][i].clone(), b["desired"][i].clone())
                 for b in StreamLoader(ShardStream(cfg, None)) for i, sid in enumerate(b["sample_id"])}
    kept, views = [], []
    for b in StreamLoader(ShardStream(cfg, None), num_workers=workers):
        kept.append(b)
        views.append((b["sample_id"][-1], b["desired"][-1:]))
    assert len(kept) > SLOTS * workers
    for b in kept:
        for i, sid in enumerate(b["sample_id"]):
            np.testing.assert_array_equal(b["current"][i].numpy(), reference[sid][0].numpy())
            np.testing.assert_array_equal(b["desired"][i].numpy(), reference[sid][1].numpy())
    for sid, v in views:
        np.testing.assert_array_equal(v[0].numpy(), reference[sid][1].numpy())


def test_dropped_batches_are_right_while_buffers_cycle(dataset):
    """The ordinary loop (each batch dropped before the next) reuses buffers; every batch is
    still the reference's."""
    cfg = LoaderConfig((str(dataset),), batch_size=2, seed=6)
    reference = {sid: b["current"][i].clone() for b in StreamLoader(ShardStream(cfg, None)) for i, sid in enumerate(b["sample_id"])}
    seen = 0
    loader = StreamLoader(ShardStream(cfg, None), num_workers=1)
    for b in loader:
        for i, sid in enumerate(b["sample_id"]):
            np.testing.assert_array_equal(b["current"][i].numpy(), reference[sid].numpy())
            seen += 1
    assert seen == len(reference)
    # More batches came in slots than there are slots: slots were freed and refilled.
    assert loader.last_ring.slotted == len(reference) // 2 > SLOTS


def test_reuse_can_be_turned_off(dataset):
    cfg = LoaderConfig((str(dataset),), batch_size=4, seed=2)
    reference = [b["current"].clone() for b in StreamLoader(ShardStream(cfg, None))]
    loader = StreamLoader(ShardStream(cfg, None), num_workers=1, reuse_buffers=False)
    got = [b["current"] for b in loader]
    assert loader.last_ring is None and len(got) == len(reference)
    assert all(np.array_equal(a.numpy(), b.numpy()) for a, b in zip(got, reference))
