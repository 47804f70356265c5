"""Shared-memory image buffers that DataLoader workers reuse from batch to batch.

A worker's batch travels to the main process as a handle to shared memory. Allocating a
fresh segment per batch (what torch's collate does in workers) makes the worker fault in and
zero every page again: at 128 px that was about a tenth of a sample's cost, as much as all the
MCAP reading. Here each worker keeps a few segments (:data:`SLOTS` by default) and refills one only when
the main process says it is free.

The main process says so only once every tensor that uses the segment is gone: it holds a
weak reference to the storage of each batch it received (views and slices keep a storage
alive), and at each new batch marks the slots of dead storages free in a small shared table.
A batch kept by the training loop (or a view of it) therefore keeps its slot; when all slots
are taken the worker allocates a fresh segment for that batch, as before. A buffer is never
rewritten while anything in the main process can still read it, and a worker never waits.
What the main process cannot see is a tensor it sent to a third process (through a
torch.multiprocessing queue, say): that process maps the same segment, so the tensor must
be cloned before it is sent, or the loader built with ``reuse_buffers=False``.
"""

from __future__ import annotations

import torch
from torch.multiprocessing.reductions import StorageWeakRef

SLOTS = 6
"""Buffers per worker by default: the DataLoader's prefetched batches (2 per worker by
default), the one the training loop holds, and some slack (StreamLoader uses
``prefetch_factor + 4``)."""

FREE, BUSY = 0, 1


def _shared_bytes(n: int) -> torch.Tensor:
    """A 1-d uint8 tensor of ``n`` bytes in shared memory (what DataLoader workers send as a
    handle, not as a copy)."""
    proto = torch.empty(0, dtype=torch.uint8)
    return proto.new(proto._typed_storage()._new_shared(n, device=proto.device))


class BufferRing:
    """Main-process side: the slot table shared with the workers and the batches out."""

    def __init__(self, workers: int, slots: int = SLOTS):
        self.table = torch.zeros((workers, slots), dtype=torch.uint8).share_memory_()
        self._out: list[tuple[int, int, StorageWeakRef]] = []
        self.slotted = 0  # batches that came in a slot (a fresh segment otherwise)

    def received(self, batch: dict) -> None:
        """Note the slot of a batch that just arrived, then free the slots of those that died."""
        slot = batch.pop("ring_slot", None)
        if slot is not None:
            self.slotted += 1
            self._out.append((slot[0], slot[1], StorageWeakRef(batch["current"].untyped_storage())))
        alive = []
        for w, s, ref in self._out:
            if ref.expired():
                self.table[w, s] = FREE
            else:
                alive.append((w, s, ref))
        self._out = alive


class WorkerBuffers:
    """Worker side: its row of the slot table and its segments."""

    def __init__(self, table_row: torch.Tensor, worker: int):
        self.row, self.worker = table_row, worker
        self.segments: dict[int, torch.Tensor] = {}

    def take(self, n: int) -> tuple[torch.Tensor, tuple[int, int] | None]:
        """``n`` bytes of shared memory and the slot they belong to (None: a fresh segment,
        every slot being still in use)."""
        for s in range(len(self.row)):
            if int(self.row[s]) == FREE:
                seg = self.segments.get(s)
                if seg is None or seg.numel() < n:
                    seg = self.segments[s] = _shared_bytes(n)
                self.row[s] = BUSY
                return seg[:n], (self.worker, s)
        return _shared_bytes(n), None
