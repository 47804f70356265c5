"""Streaming loader under torch.distributed (2 CPU processes, gloo): rank 0's snapshot of a
live manifest is the one every rank uses, so ranks partition each epoch exactly even when a
shard is added between their manifest reads."""

import json
import time

import pytest
import torch.distributed as dist
import torch.multiprocessing as mp

from livedata import withhold_last_shard
from cnsdata.dataset.manifest import add_shard, read_manifest
from cnsdata.dataset.shards import read_shard


def _rank(rank, root, init, out, late):
    from cnsdata.dataset.manifest import ShardEntry
    from cnstrain.data import LoaderConfig, ShardStream, StreamLoader

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        dist.barrier()
        if rank == 1:
            time.sleep(1.0)  # rank 0 has read the manifest (3 shards) by now ...
            add_shard(root, ShardEntry(**late))  # ... and a collector finishes another one
        loader = StreamLoader(ShardStream(LoaderConfig((root,), batch_size=3, seed=9), None))
        epochs = [[i for b in loader for i in b["sample_id"]] for _ in range(2)]
        with open(f"{out}/rank{rank}.json", "w") as f:
            json.dump(epochs, f)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset  # conftest.py: 4 shards of 8 samples, 2 a scene


def test_ranks_share_rank0_snapshot_of_a_live_manifest(dataset, tmp_path):
    live = tmp_path / "live"
    late = withhold_last_shard(dataset, live)
    m = read_manifest(live)
    ids = {e.name: [s.sample_id for s in read_shard(live / "shards" / e.name, decode_images=False)] for e in m.shards + [late]}
    late_d = {"name": late.name, "samples": late.samples, "sha256": late.sha256, "first_index": late.first_index, "extra": late.extra}
    mp.spawn(_rank, args=(str(live), f"file://{tmp_path}/pg", str(tmp_path), late_d), nprocs=2, join=True)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    first = sorted(i for e in m.shards for i in ids[e.name])
    every = sorted(i for v in ids.values() for i in v)
    for epoch, truth in ((0, first), (1, every)):
        a, b = ranks[0][epoch], ranks[1][epoch]
        assert len(a) == len(b) == len(truth) // 2
        assert not set(a) & set(b) and sorted(a + b) == truth
