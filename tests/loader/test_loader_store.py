"""Streaming loader over a dataset in an object store (a real S3-compatible server): the same
epochs, sample for sample and pixel for pixel, as from the local copy, with 0 and 2 workers and
a cache smaller than the dataset; mid-epoch resume; a live store dataset growing at epoch
boundaries; and a server that goes away mid-epoch costs retries, not the run."""

import threading
import time

import pytest

from cnsdata import storage
from cnsdata.dataset.manifest import add_shard, read_manifest, write_manifest
from cnsdata.objectcache import ObjectCache
from cnstrain.data import AugmentConfig, LoaderConfig, ShardStream, StreamLoader

from s3server import upload_dataset  # noqa: E402
from test_loader_resume import record, roundtrip, take  # noqa: E402

pytestmark = pytest.mark.store


@pytest.fixture(scope="module")
def remote(s3, tiny_dataset):
    """conftest.py's tiny dataset (4 shards of 8 samples), uploaded to the store."""
    return upload_dataset(tiny_dataset, s3.url("loader"))


def config(location, cache, **kw):
    aug = AugmentConfig(noise_std=3.0, blur_prob=0.5)
    args = dict(batch_size=3, seed=11, image_size=(48, 40), augment=aug, window_shards=2, cache_dir=str(cache))
    args.update(kw)
    return LoaderConfig((str(location),), **args)


def epochs(cfg, n, workers, split="train"):
    loader = StreamLoader(ShardStream(cfg, split), num_workers=workers)
    return [[record(b) for b in loader] for _ in range(n)]


@pytest.mark.parametrize("workers, cache_shards", [(0, None), (2, 3)])
def test_store_epochs_are_the_local_epochs(remote, tiny_dataset, tmp_path, monkeypatch, workers, cache_shards):
    """Two epochs (a cold cache, then a warm one); with a cache of 3 shards for 4, shards are
    evicted and fetched again, and the bytes stay the same."""
    from cnstrain.data import snapshot

    monkeypatch.setattr(snapshot, "_SPLIT_CACHE", {})  # this process has indexed no split yet
    shard = max(p.stat().st_size for p in (tiny_dataset / "shards").glob("*.mcap"))
    limit = None if cache_shards is None else cache_shards * shard
    local = epochs(config(tiny_dataset, tmp_path / "unused"), 2, workers)
    store = epochs(config(remote, tmp_path / "cache", cache_bytes=limit), 2, workers)
    assert store == local and len(local[0]) >= 5
    cache = ObjectCache(tmp_path / "cache", limit)
    assert 0 < cache.size() <= (limit or float("inf"))
    assert len(list((tmp_path / "cache" / "aux").glob("*.splits"))) == 4  # split index kept on disk


def test_resume_mid_epoch_from_the_store(remote, tiny_dataset, tmp_path):
    reference = epochs(config(tiny_dataset, tmp_path / "unused"), 1, 0)[0]
    cfg = config(remote, tmp_path / "cache")
    first = StreamLoader(ShardStream(cfg, "train"))
    got = take(first, 2)
    state = roundtrip(first.state_dict())
    assert state["datasets"] == [remote]
    resumed = StreamLoader(ShardStream(cfg, "train"), num_workers=2)
    resumed.load_state_dict(state)
    got += [record(b) for b in resumed]
    assert got == reference


def test_a_live_store_dataset_grows_at_epoch_boundaries(s3, tiny_dataset, tmp_path):
    url = upload_dataset(tiny_dataset, s3.url("live"))
    full = read_manifest(url)
    first, late = full.shards[:3], full.shards[3]
    full.shards = first
    write_manifest(url, full)  # the fourth shard's object is there, but not listed
    loader = StreamLoader(ShardStream(LoaderConfig((url,), batch_size=4, seed=3, cache_dir=str(tmp_path)), None))
    epoch0 = []
    for batch in loader:
        epoch0 += batch["sample_id"]
        if len(epoch0) == 8:
            add_shard(url, late)  # a collector lists a shard mid-epoch (compare-and-swap)
    assert len(epoch0) == 24
    epoch1 = [i for batch in loader for i in batch["sample_id"]]
    assert len(epoch1) == 32 and set(epoch0) < set(epoch1)


def test_a_server_stopped_mid_epoch_costs_retries_not_the_run(s3, tiny_dataset, tmp_path):
    """The server is killed after the first batch and back 2 s later; the epoch is the local
    one, and the loader retried in between."""
    kw = dict(window_shards=1, augment=None, prefetch_windows=1)
    reference = epochs(config(tiny_dataset, tmp_path / "unused", **kw), 1, 0, split=None)[0]
    url = upload_dataset(tiny_dataset, s3.url("outage"))
    loader = StreamLoader(ShardStream(config(url, tmp_path / "cache", **kw), None))
    retried = storage.retries()
    restart = threading.Thread(target=lambda: (time.sleep(2.0), s3.start()))
    got = []
    try:
        for batch in loader:
            got.append(record(batch))
            if len(got) == 1:
                s3.stop()
                restart.start()
    finally:
        if restart.is_alive() or s3.proc is None:
            restart.join()
    assert got == reference
    assert storage.retries() > retried


def test_a_damaged_object_is_a_corrupt_shard_naming_its_url(s3, tiny_dataset, tmp_path):
    from cnsdata.errors import ShardError
    from cnsdata.storage import open_root

    url = upload_dataset(tiny_dataset, s3.url("damaged"))
    root = open_root(url)
    data = bytearray(root.read_bytes("shards/shard-00001.mcap"))
    data[-100] ^= 0xFF  # one flipped byte, in the summary section: no CRC there, the sha256 sees it
    root.write_bytes("shards/shard-00001.mcap", bytes(data))
    cfg = LoaderConfig((url,), batch_size=4, seed=0, cache_dir=str(tmp_path))
    with pytest.raises(ShardError, match=rf"^{url}/shards/shard-00001.mcap: object's sha256 .* differs from the manifest"):
        [b for b in StreamLoader(ShardStream(cfg, None))]
    skipping = StreamLoader(ShardStream(LoaderConfig((url,), batch_size=4, seed=0, cache_dir=str(tmp_path),
                                                     skip_corrupt=True), None))
    with pytest.warns(RuntimeWarning, match="shard-00001"):
        ids = [i for b in skipping for i in b["sample_id"]]
    assert len(ids) == 24 and skipping.stats["corrupt_shards"] == 1


def test_a_cache_that_cannot_hold_a_shard_names_the_file_it_was_writing(remote, tmp_path):
    """A real write failure (files limited to 20 kB: EFBIG, as a full disk gives ENOSPC) while
    a shard is fetched into the cache: an OSError naming the cache file, which the command line
    turns into one line (cnsdata.errors.report_user_errors), and no partial file left."""
    import errno
    import resource
    import signal

    cache = tmp_path / "cache"
    loader = StreamLoader(ShardStream(LoaderConfig((remote,), batch_size=4, seed=0, cache_dir=str(cache)), None))
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))
    try:
        with pytest.raises(OSError) as failed:
            next(iter(loader))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    assert failed.value.errno == errno.EFBIG and failed.value.filename.startswith(str(cache))
    assert not [p for p in cache.rglob("*") if p.is_file() and p.stat().st_size > 0]  # lock files are empty


def test_val_scene_traits_read_from_the_store_are_the_local_ones(remote, tiny_dataset):
    """cnstrain val --bins by scene on a source in the store: each sample's scene traits, read
    from the scene specs of the shard that holds it (fetched), are those of the local copy."""
    from pathlib import Path

    from cnsdata.dataset.shards import read_shard
    from cnstrain.recipe import load_train_recipe
    from cnstrain.val import SceneTraits

    tiny = Path(__file__).resolve().parents[2] / "recipes/train/tiny-P.toml"

    def traits(location):
        return SceneTraits(load_train_recipe(tiny, [f'data.sources=[{{path="{location}"}}]']))

    local, store = traits(tiny_dataset), traits(remote)
    samples = [s for p in sorted((tiny_dataset / "shards").glob("*.mcap")) for s in read_shard(p, decode_images=False)]
    got = [store(0, s.index, s.scene_id) for s in samples]
    assert got == [local(0, s.index, s.scene_id) for s in samples] and all(g is not None for g in got)
    assert store(0, 10_000, samples[0].scene_id) is None  # an index no shard holds
