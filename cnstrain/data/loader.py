"""The streaming loader: an ``IterableDataset`` of batches over MCAP shards.

How an epoch is cut (docs/loader.md has the whole story):

* the epoch's global sequence of samples comes from :mod:`.order` (a pure function of
  seed, epoch and the shard snapshot taken at the epoch's start);
* rank r of R takes global positions r, r + R, r + 2R, ... up to ``N // R`` samples each
  (the global tail of ``N % R`` samples is dropped, a different one every epoch);
* a rank's samples are cut into batches of ``batch_size`` consecutive local positions and
  batch k goes to DataLoader worker k % W. The DataLoader asks its workers round-robin, so
  the main process receives batch 0, 1, 2, ... whatever W is: the sequence of batches (and
  of samples) is the same for any number of workers.

The dataset yields whole batches (use ``DataLoader(stream, batch_size=None)``, which
:class:`StreamLoader` does), so a batch is exactly one block of positions even when samples
of a corrupt shard are skipped. The main process tells the stream what it consumed
(:meth:`ShardStream.advance`, called by :class:`StreamLoader`), which is all the state a
checkpoint needs: epoch, position and the epoch's shard list.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from cnsdata.errors import UserError
from cnsdata.objectcache import ObjectCache
from cnsdata.storage import open_root, parse_storage_options

from .augment import AugmentConfig
from .order import EpochPlan, apportion, epoch_end, num_blocks, rank_length, slot_blocks
from .reader import SlotReader, StreamView
from .ring import BufferRing
from .snapshot import Snapshot, take_snapshot

STATE_FORMAT = "cnstrain.loader/1"
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class LoaderConfig:
    """What the loader reads and how it orders, cuts and transforms it."""

    datasets: tuple[str, ...]
    """Dataset directories (each holding a ``dataset.json``), e.g. offline then DAgger data, or
    object-store URLs (``s3://bucket/prefix``)."""
    weights: tuple[float, ...] | None = None
    """Share of each dataset in an epoch. None: proportional to their sizes (every sample
    exactly once). Otherwise source s contributes ``round(w_s / sum(w) * epoch_samples)``
    samples: a random subset (whole shards, the last one cut) when that is fewer than it
    holds, full passes plus such a subset when more (samples then repeat within the epoch,
    with different augmentations). Empty datasets get no share."""
    epoch_samples: int | None = None
    """Samples per epoch over all ranks; None: the sum of the datasets' sizes. Smaller
    epochs also mean more frequent re-scans of live manifests."""
    batch_size: int = 32
    """Samples per batch (per rank)."""
    image_size: tuple[int, int] | None = None
    """Output (height, width) in pixels; None keeps the stored resolution. K is rescaled."""
    seed: int = 0
    """Seed of the order and of the augmentations."""
    shuffle: bool = True
    """Permute shards and samples each epoch; False keeps manifest and file order."""
    window_shards: int = 4
    """Shards shuffled together (the shuffle buffer, in shards)."""
    augment: AugmentConfig | None = None
    """Photometric augmentations (None: off, the default and what validation uses)."""
    skip_corrupt: bool = False
    """False: a corrupt shard raises ShardError naming it. True: warn once, skip its
    samples, count them in :attr:`StreamLoader.stats`."""
    validate_crcs: bool = True
    """Check the MCAP chunk CRCs while reading (catches flipped bits)."""
    drop_last: bool = False
    """Drop a rank's last batch of an epoch when it is shorter than ``batch_size``."""
    matches: tuple[int, int] | None = None
    """Patch grid (H16, W16) of the output images for which each batch carries the
    ground-truth coarse correspondences ``match_xy`` (computed from the stored depth maps, see
    :func:`cnsdata.geometry.correspondence.coarse_matches`); None: none are computed and depth
    is not read."""
    storage_options: tuple[str, ...] = ()
    """``KEY=VALUE`` options of the object-store client for URL datasets
    (:func:`cnsdata.storage.parse_storage_options`); the environment and ``~/.aws`` also apply."""
    cache_dir: str | None = None
    """Folder of the local cache of store shards (None: ``$CNSDATA_CACHE/shards``), shared by
    the workers and by every run on the machine (:mod:`cnsdata.objectcache`)."""
    cache_bytes: int | None = None
    """Size limit of that cache; least recently used shards are evicted past it (None:
    ``$CNSDATA_SHARD_CACHE_GB``, default 10 GiB). Give it at least two windows of shards."""
    prefetch_windows: int = 1
    """Windows ahead of the current one whose store shards a worker downloads in the
    background (0: only the current window's)."""

    def __post_init__(self):
        if not self.datasets:
            raise ValueError("loader.datasets must name at least one dataset directory")
        if self.weights is not None:
            if len(self.weights) != len(self.datasets):
                raise ValueError(f"loader.weights has {len(self.weights)} entries for {len(self.datasets)} datasets")
            if any(w < 0 for w in self.weights) or sum(self.weights) <= 0:
                raise ValueError(f"loader.weights must be >= 0 with a positive sum, got {self.weights}")
        if self.epoch_samples is not None and self.epoch_samples < 1:
            raise ValueError(f"loader.epoch_samples must be >= 1, got {self.epoch_samples}")
        if self.batch_size < 1:
            raise ValueError(f"loader.batch_size must be >= 1, got {self.batch_size}")
        if self.seed < 0:
            raise ValueError(f"loader.seed must be >= 0, got {self.seed}")
        if self.window_shards < 1:
            raise ValueError(f"loader.window_shards must be >= 1, got {self.window_shards}")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ValueError(f"loader.image_size must be (height, width) in pixels, got {self.image_size}")
        if self.matches is not None and (len(self.matches) != 2 or min(self.matches) < 1):
            raise ValueError(f"loader.matches must be a patch grid (H16, W16), got {self.matches}")
        if self.prefetch_windows < 0 or (self.cache_bytes is not None and self.cache_bytes < 0):
            raise ValueError("loader.prefetch_windows and loader.cache_bytes must be >= 0")

    @classmethod
    def from_recipe(cls, recipe) -> "LoaderConfig":
        """The loader configuration of a training recipe (:class:`cnstrain.recipe.TrainRecipe`):
        the one path from ``[data]`` / ``[train]`` / ``[model]`` to the loader, used by
        ``cnstrain fit`` and ``cnstrain val``.

        - ``datasets``: the ``[[data.sources]]`` paths, in order;
        - ``weights``: their ``weight`` s, or None with a single source (one source takes the
          whole epoch whatever its weight: every sample once);
        - ``epoch_samples``: ``data.epoch_samples``, 0 meaning None (the sources' size);
        - ``batch_size`` and ``seed``: ``train.batch_size`` (per rank) and ``train.seed``;
        - ``image_size``: ``model.image_size`` square;
        - ``augment``: the default :class:`AugmentConfig` when ``data.augment``, else None;
        - ``skip_corrupt``: ``data.skip_corrupt``;
        - ``matches``: the model's patch grid when the recipe needs ground-truth matches
          (:attr:`~cnstrain.recipe.TrainRecipe.matches`), else None;
        - ``storage_options``: ``data.storage_options``.

        Everything else keeps the dataclass defaults (shuffled, CRCs checked, last batch kept);
        validation reads :meth:`for_validation` of the result."""
        d, m = recipe.data, recipe.model
        weights = tuple(s.weight for s in d.sources)
        return cls(
            datasets=tuple(s.path for s in d.sources),
            weights=None if len(weights) == 1 else weights,
            epoch_samples=d.epoch_samples or None,
            batch_size=recipe.train.batch_size,
            image_size=(m.image_size, m.image_size),
            seed=recipe.train.seed,
            augment=AugmentConfig() if d.augment else None,
            skip_corrupt=d.skip_corrupt,
            matches=(m.image_size // m.patch,) * 2 if recipe.matches else None,
            storage_options=d.storage_options,
        )

    def for_validation(self) -> "LoaderConfig":
        """The same data in file order, without augmentation."""
        return dataclasses.replace(self, shuffle=False, augment=None)


def _dist_rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardStream(IterableDataset):
    """Batches of one split of one or more datasets, for one rank.

    Iterating yields the rest of the current epoch (from :attr:`position`); the main process
    calls :meth:`advance` with each batch it takes, which moves the position and, after the
    epoch's last batch, starts the next epoch with a fresh snapshot of the manifests.

    Under torch.distributed with ``world_size`` > 1, taking a snapshot is collective (rank 0
    broadcasts its shard list): construct the stream, call :meth:`next_epoch` and reach epoch
    ends on every rank together. A stream only one rank reads should be built with
    ``rank=0, world_size=1``.
    Each batch :class:`StreamLoader` hands out is a dict (iterated bare, the stream yields the
    small fields K ... position as numpy arrays, which StreamLoader wraps as tensors, and
    workers of a StreamLoader add a ``ring_slot`` that it removes):

    ==================  ===============================  ===================================
    key                 type                             content
    ==================  ===============================  ===================================
    current, desired    uint8 tensor [b, 3, H, W]        RGB images
    K                   float32 tensor [b, 3, 3]         intrinsics at the output resolution
    d_star              float32 tensor [b]               scene scale (metres)
    label               float32 tensor [b, 6]            normalised PBVS velocity [nu; omega]
    index               int64 tensor [b]                 sample index in its dataset
    source              int64 tensor [b]                 dataset index in ``datasets``
    position            int64 tensor [b]                 global position in the epoch
    match_xy            float32 tensor [b, N16, 2]       (``matches`` set) where each current
                                                         patch lands in the desired image,
                                                         desired patch units, NaN: not seen
    sample_id, split    list[str]                        as stored
    scene_id            list[str]                        as stored: the scene spec is the
                                                         shard's attachment scenes/ID.json
    epoch               int                              epoch of the batch
    block               tuple[int, int]                  local [begin, end) positions covered
    skipped             int                              positions of the block skipped (corrupt)
    corrupt             list[(str, str)]                 (shard path, reason) first met (skip mode)
    bad_samples         list[str]                        samples whose image did not decode (skip mode)
    ==================  ===============================  ===================================
    """

    def __init__(self, config: LoaderConfig, split: str | None = "train", rank: int | None = None, world_size: int | None = None):
        super().__init__()
        if split is not None and split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS} or None, got {split!r}")
        r, w = _dist_rank_world()
        self.config, self.split = config, split
        self.rank = r if rank is None else int(rank)
        self.world_size = w if world_size is None else int(world_size)
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} is not in [0, {self.world_size})")
        options = parse_storage_options(config.storage_options)
        self.roots = [open_root(d, options) for d in config.datasets]
        self.cache = None if all(r.is_local for r in self.roots) else ObjectCache(config.cache_dir, config.cache_bytes)
        self.epoch = 0
        self.position = 0  # local: samples of this rank consumed in the current epoch
        self.stats = {"corrupt_shards": 0, "skipped_samples": 0, "bad_samples": 0}
        self._corrupt_seen: set[str] = set()
        self.ring_table = None  # the workers' shared buffers, set by StreamLoader while it runs
        self._set_snapshot(self._take())

    # ------------------------------------------------------------------- epoch bookkeeping

    def _take(self, only=None) -> Snapshot:
        """Snapshot the manifests. Under torch.distributed, rank 0 reads them and sends the
        shard list to the others, so every rank builds the same epoch even while a live
        manifest changes between their reads (all ranks reach an epoch boundary together)."""
        c = self.config
        if only is None and self._shared_snapshot():
            desc = [None]
            if self.rank == 0:
                snap = take_snapshot(self.roots, self.split, c.validate_crcs, c.skip_corrupt, cache=self.cache)
                desc = [snap.describe()]
            torch.distributed.broadcast_object_list(desc, src=0)
            if self.rank == 0:
                return snap
            only = desc[0]
        return take_snapshot(self.roots, self.split, c.validate_crcs, c.skip_corrupt, only, cache=self.cache)

    def _shared_snapshot(self) -> bool:
        if self.world_size == 1 or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return False
        return torch.distributed.get_world_size() == self.world_size and torch.distributed.get_rank() == self.rank

    def _set_snapshot(self, snap: Snapshot) -> None:
        self.snapshot = snap
        for path, reason in snap.corrupt.items():  # found while indexing splits: left out of the epoch
            self._note_corrupt(path, reason)
        self._plan_cache: EpochPlan | None = None
        if self.epoch_length() == 0:
            what = "samples" if self.split is None else f"{self.split} samples"
            raise UserError(f"the datasets hold no {what}", ", ".join(map(str, self.roots)))

    def _note_corrupt(self, path: str, reason: str) -> None:
        """Count a corrupt shard once (with all the samples its manifest lists) and warn once."""
        if path not in self._corrupt_seen:
            self._corrupt_seen.add(path)
            self.stats["corrupt_shards"] += 1
            self.stats["skipped_samples"] += next((r.samples for refs in self.snapshot.shards for r in refs if str(r.path) == path), 0)
            warnings.warn(f"skipping corrupt shard: {reason}", RuntimeWarning, stacklevel=3)

    def quotas(self) -> np.ndarray:
        """Samples each source contributes to the current epoch (over all ranks)."""
        sizes = self.snapshot.sizes()
        total = int(self.config.epoch_samples or sizes.sum())
        w = sizes.astype(np.float64) if self.config.weights is None else np.asarray(self.config.weights, dtype=np.float64)
        return apportion(total, np.where(sizes > 0, w, 0.0))

    def plan(self) -> EpochPlan:
        """The global sequence of the current epoch."""
        if self._plan_cache is None or self._plan_cache.epoch != self.epoch:
            c = self.config
            offsets = [[r.offsets for r in refs] for refs in self.snapshot.shards]
            self._plan_cache = EpochPlan(offsets, self.quotas(), c.seed, self.epoch, c.window_shards, c.shuffle)
        return self._plan_cache

    def epoch_length(self) -> int:
        """Samples of this rank in the current epoch."""
        return rank_length(int(self.quotas().sum()), self.world_size)

    def _end(self) -> int:
        return epoch_end(self.epoch_length(), self.config.batch_size, self.config.drop_last)

    def batches_left(self) -> int:
        """Batches of the current epoch not yet consumed."""
        return num_blocks(self.position, self._end(), self.config.batch_size)

    def advance(self, batch: dict) -> None:
        """Record that the main process took ``batch``; the epoch rolls over after its last."""
        begin, end = batch["block"]
        if batch["epoch"] != self.epoch or begin != self.position:
            raise RuntimeError(
                f"loader out of step: got epoch {batch['epoch']} block {begin}-{end}, expected epoch "
                f"{self.epoch} from position {self.position} (persistent_workers must be off, and every "
                "batch must be passed to advance in order)"
            )
        for path, reason in batch["corrupt"]:
            self._note_corrupt(path, reason)
        for reason in batch["bad_samples"]:
            self.stats["bad_samples"] += 1
            warnings.warn(f"skipping a sample: {reason}", RuntimeWarning, stacklevel=2)
        self.position = end
        if self.position >= self._end():
            self.next_epoch()

    def next_epoch(self) -> None:
        """Start the next epoch now, re-reading the manifests (new shards join here)."""
        self.epoch += 1
        self.position = 0
        self._set_snapshot(self._take())

    def state_dict(self) -> dict:
        """Small and JSON-able (loads with ``torch.load(weights_only=True)``)."""
        c = self.config
        return {
            "format": STATE_FORMAT,
            "seed": c.seed,
            "split": self.split,
            "datasets": [str(r) for r in self.roots],
            "epoch": self.epoch,
            "position": self.position * self.world_size,  # global samples consumed
            "world_size": self.world_size,
            "order": self._order_key(),
            "shards": self.snapshot.describe(),
            "stats": dict(self.stats),
        }

    def _order_key(self) -> dict:
        """The settings besides the seed that shape an epoch's order."""
        c = self.config
        return {
            "weights": None if c.weights is None else [float(w) for w in c.weights],
            "epoch_samples": c.epoch_samples,
            "window_shards": c.window_shards,
            "shuffle": c.shuffle,
            "drop_last": c.drop_last,
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue exactly where ``state`` was taken: same epoch, same shard list, next sample."""
        if state.get("format") != STATE_FORMAT:
            raise UserError(f"loader state has format {state.get('format')!r}, expected {STATE_FORMAT!r}")
        mine = {
            "seed": self.config.seed,
            "split": self.split,
            "datasets": [str(r) for r in self.roots],
            "order": self._order_key(),
        }
        for key, value in mine.items():
            if state[key] != value:
                raise UserError(f"loader state was saved with {key} = {state[key]!r}, this run has {value!r}")
        if state["position"] % self.world_size:
            raise UserError(
                f"loader state at global position {state['position']} cannot be split over {self.world_size} ranks"
            )
        self.epoch = int(state["epoch"])
        self.position = int(state["position"]) // self.world_size
        self._set_snapshot(self._take(only=state["shards"]))
        self.stats = dict(state.get("stats", self.stats))
        if self.position >= self._end():
            self.next_epoch()

    # ------------------------------------------------------------------------- iteration

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        epoch, start, end = self.epoch, self.position, self._end()
        view = StreamView(self.config, self.snapshot, self.rank, self.world_size, frozenset(self._corrupt_seen),
                          self.ring_table)
        reader = SlotReader(view, self.plan(), epoch, (start, end, self.config.batch_size, worker, workers), self.cache)
        try:
            for begin, stop in slot_blocks(start, end, self.config.batch_size, worker, workers):
                yield reader.batch(begin, stop)
        finally:
            reader.close()


class StreamLoader:
    """A DataLoader over a :class:`ShardStream` that keeps the stream's state in step.

    ``for batch in loader`` runs the rest of the current epoch; each batch is counted as
    consumed when it is handed out, so :meth:`state_dict` taken after processing a batch
    resumes with the next one. A fresh DataLoader (and fresh workers, carrying the new
    epoch's snapshot) is made per epoch; workers are never persistent.

    With workers, each batch's images live in a shared-memory buffer that its worker refills
    once nothing in this process uses the batch any more (``reuse_buffers``; see
    :mod:`.ring`). A tensor handed to *another* process shares that memory unseen: clone it
    first, or pass ``reuse_buffers=False`` (a fresh buffer per batch, slower).
    """

    def __init__(self, stream: ShardStream, num_workers: int = 0, reuse_buffers: bool = True, **dataloader_kwargs):
        for key in ("batch_size", "persistent_workers", "sampler", "batch_sampler", "shuffle", "collate_fn", "drop_last"):
            if key in dataloader_kwargs:
                raise ValueError(f"StreamLoader sets {key} itself (the stream batches, orders and resumes)")
        self.stream = stream
        self.num_workers = int(num_workers)
        self.dataloader_kwargs = dataloader_kwargs  # pin_memory, prefetch_factor, timeout, ...
        self.reuse_buffers = bool(reuse_buffers)  # workers refill released image buffers (.ring)
        self._pin = bool(dataloader_kwargs.get("pin_memory")) and torch.cuda.is_available()
        self.last_ring: BufferRing | None = None  # the workers' buffer table of the last epoch run

    def __len__(self) -> int:
        return self.stream.batches_left()

    def __iter__(self) -> Iterator[dict]:
        slots = int(self.dataloader_kwargs.get("prefetch_factor") or 2) + 4  # in flight, held, slack
        ring = BufferRing(self.num_workers, slots) if self.num_workers > 0 and self.reuse_buffers else None
        self.last_ring = ring
        self.stream.ring_table = None if ring is None else ring.table  # travels to the workers
        dl = DataLoader(
            self.stream, batch_size=None, num_workers=self.num_workers, persistent_workers=False,
            collate_fn=_as_sent, **self.dataloader_kwargs
        )
        it = iter(dl)
        try:
            for batch in it:
                if ring is not None:
                    ring.received(batch)
                self.stream.advance(batch)
                if batch["sample_id"]:  # a block whose samples were all skipped yields nothing
                    yield _tensors(batch, self._pin)
                batch = None  # hold no reference while waiting for the next: its slot can be freed
        except UserError as exc:
            raise _one_line(exc) from None
        finally:
            self.stream.ring_table = None
            # Stop workers now: left to the garbage collector (an error's traceback holds the
            # iterator, as does a loop left early) they wait out join timeouts of seconds.
            shutdown = getattr(it, "_shutdown_workers", None)
            if shutdown is not None:
                shutdown()

    @property
    def epoch(self) -> int:
        return self.stream.epoch

    @property
    def stats(self) -> dict:
        """Training metrics (skip mode): ``corrupt_shards``, the distinct shards skipped so far;
        ``skipped_samples``, the samples their manifests list (all splits, counted once);
        ``bad_samples``, samples dropped because an image did not decode (each time); plus
        ``epoch``."""
        return dict(self.stream.stats, epoch=self.stream.epoch)

    def rewind(self) -> None:
        """Back to the start of the current epoch (for a validation pass that was cut short)."""
        self.stream.position = 0

    def state_dict(self) -> dict:
        return self.stream.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stream.load_state_dict(state)


ARRAY_KEYS = ("K", "d_star", "label", "index", "source", "position", "match_xy")


def _as_sent(batch: dict) -> dict:
    """The DataLoader's per-item conversion, which does nothing: the stream's small arrays stay
    numpy until they reach the main process (see :func:`_tensors`)."""
    return batch


def _tensors(batch: dict, pin: bool = False) -> dict:
    """The batch as documented in :class:`ShardStream`: the small numpy arrays as tensors (no
    copy; pinned when the DataLoader pins, which skips numpy arrays)."""
    for key in ARRAY_KEYS:
        if key not in batch:
            continue
        t = torch.from_numpy(batch[key])
        batch[key] = t.pin_memory() if pin else t
    return batch


def _one_line(exc: UserError) -> UserError:
    """A UserError re-raised by the DataLoader from a worker carries the worker's traceback
    in its message; keep the original one line."""
    text = str(exc)
    if "\n" not in text:
        return exc
    prefix = f"{type(exc).__module__}.{type(exc).__name__}: "
    lines = [ln for ln in text.splitlines() if ln.startswith(prefix)]
    return type(exc)(lines[-1][len(prefix):] if lines else text.splitlines()[-1])

