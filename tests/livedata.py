"""A live dataset for loader tests: a copy whose manifest does not list its last shard yet."""

import shutil

from cnsdata.dataset.manifest import read_manifest, write_manifest


def withhold_last_shard(dataset, dest):
    """Copy ``dataset`` to ``dest`` and unlist its last shard; returns that shard's entry (to
    add back with cnsdata.dataset.manifest.add_shard, as a DAgger collector would)."""
    shutil.copytree(dataset, dest)
    m = read_manifest(dest)
    late = m.shards[-1]
    m.shards = m.shards[:-1]
    write_manifest(dest, m)
    return late
