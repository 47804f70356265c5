"""One DataLoader worker's reading: its samples of each window, decoded into batches.

Which global positions belong to a worker comes from :mod:`.order`; this module turns them
into shard reads (one sequential pass per shard of a window, undecoded payloads held until
their batch is built) and batches (decode, resize, augment, collate).

Shards of a dataset in an object store are read from the shard cache
(:class:`cnsdata.objectcache.ObjectCache`, shared by the workers of the machine): when a
worker starts on window w it has the shards of its next ``prefetch_windows`` windows
downloaded in the background (two threads), so that a window's reads rarely wait for the
store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

from cnsdata.dataset.shards import decode_depth
from cnsdata.errors import ShardError, UserError
from cnsdata.geometry import relative_pose
from cnsdata.geometry.correspondence import coarse_matches

from .augment import sample_rng
from .decode import decode_sample
from .mcap_read import read_pairs
from .order import EpochPlan, local_to_global, slot_positions
from .ring import WorkerBuffers
from .snapshot import Snapshot


def sample_matches(rec: dict, depth_cur: bytes, depth_des: bytes, K, grid: tuple[int, int]) -> np.ndarray:
    """Ground-truth landing points [N16, 2] (desired patch units, NaN: not seen) of one sample
    at the output resolution (``K`` already scaled to it)."""
    T_des = np.asarray(rec["T_world_des"], dtype=np.float64).reshape(4, 4)
    T_cur = np.asarray(rec["T_world_cur"], dtype=np.float64).reshape(4, 4)
    xy, _seen = coarse_matches(decode_depth(depth_cur), decode_depth(depth_des), K, K, relative_pose(T_des, T_cur), grid)
    return xy


@dataclass(frozen=True)
class StreamView:
    """What a worker's :class:`SlotReader` needs of its stream, handed to it by the stream
    (the reader never sees the stream itself): the loader settings (a ``LoaderConfig``: its
    image size, augmentation, seed, matches, CRC and skip settings), the epoch's shards, this
    rank's place, the shards already reported corrupt (so each is reported once), and the
    workers' shared buffer table (None: no workers, or no buffer reuse)."""

    config: Any
    snapshot: Snapshot
    rank: int
    world_size: int
    corrupt_seen: frozenset[str]
    ring_table: Any = None


class SlotReader:
    """Reads the samples of one worker's blocks, a window of shards at a time.

    A window's samples of this worker are read (undecoded) in one sequential pass over each
    of its shards, held until their blocks are emitted, then released: memory is a window
    or two of compressed payloads, whatever the dataset's size.
    """

    def __init__(self, stream: StreamView, plan: EpochPlan, epoch: int, slot: tuple[int, int, int, int, int],
                 cache=None):
        self.s, self.plan, self.epoch = stream, plan, epoch
        self.cfg = stream.config
        self.cache = cache  # the ObjectCache of store shards (None: every source is local)
        self._prefetch_pool = None
        self._prefetched: set[str] = set()
        self.slot = slot  # (start, end, batch size, worker, workers): which positions are ours
        self.loaded: dict[int, dict[int, tuple | None]] = {}  # window -> global position -> payloads
        self.new_corrupt: list[tuple[str, str]] = []
        self.new_bad: list[str] = []
        self.seen = set(stream.corrupt_seen)  # a copy: the main process counts via advance()
        self.size = self.cfg.image_size
        info = get_worker_info()
        table = stream.ring_table
        self.buffers = None if info is None or table is None else WorkerBuffers(table[info.id], info.id)

    def _window_units(self, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, units, offsets) of this worker's samples in window ``w``."""
        lo, hi = int(self.plan.window_starts[w]), int(self.plan.window_starts[w + 1])
        positions = slot_positions(lo, hi, *self.slot, self.s.rank, self.s.world_size)
        units, offs = self.plan.locate(positions)
        return positions, units, offs

    def _prefetch(self, w: int) -> None:
        """Download in the background the store shards this worker reads in window ``w``."""
        if self.cache is None or w >= self.plan.num_windows:
            return
        _positions, units, _offs = self._window_units(w)
        for u in np.unique(units):
            unit = self.plan.units[u]
            ref = self.s.snapshot.shards[unit.source][unit.shard]
            if ref.root is None or ref.sha256 in self._prefetched:
                continue
            self._prefetched.add(ref.sha256)
            if self._prefetch_pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._prefetch_pool = ThreadPoolExecutor(2, thread_name_prefix="cnsv2-prefetch")
            self._prefetch_pool.submit(self._fetch_quietly, ref)

    def _fetch_quietly(self, ref) -> None:
        try:
            self.cache.ensure(ref.root, ref.rel, ref.sha256)
        except Exception:  # noqa: BLE001 (the read of the shard meets the error again and reports it)
            pass

    def close(self) -> None:
        """Stop the background downloads (those under way finish into the cache)."""
        if self._prefetch_pool is not None:
            self._prefetch_pool.shutdown(wait=False, cancel_futures=True)
            self._prefetch_pool = None

    def _load(self, w: int) -> None:
        for ahead in range(self.cfg.prefetch_windows + 1):  # this window's other shards too
            self._prefetch(w + ahead)
        positions, units, offs = self._window_units(w)
        got: dict[int, tuple | None] = {}
        for u in np.unique(units):
            unit = self.plan.units[u]
            ref = self.s.snapshot.shards[unit.source][unit.shard]
            want = {int(o): int(p) for o, p in zip(offs[units == u], positions[units == u])}
            try:
                found = self._read(ref, want)
            except ShardError as exc:
                if not self.cfg.skip_corrupt:
                    raise
                if str(ref.path) not in self.seen:
                    self.seen.add(str(ref.path))
                    self.new_corrupt.append((str(ref.path), str(exc)))
                found = {p: None for p in want.values()}
            for p, payload in found.items():
                got[p] = None if payload is None else (unit,) + payload
        self.loaded[w] = got

    def _read(self, ref, want: dict[int, int]) -> dict[int, tuple]:
        # A worker that wants every sample of a shard (one worker, or a window's last shard)
        # reads it whole: no message indexes to consult.
        wanted = None if len(want) == ref.samples else set(want)
        if ref.root is None:
            found, count = read_pairs(ref.path, wanted, self.cfg.validate_crcs, whole=self.cfg.skip_corrupt,
                                      depth=self.cfg.matches is not None)
        else:
            with self.cache.open(ref.root, ref.rel, ref.sha256) as f:
                found, count = read_pairs(ref.path, wanted, self.cfg.validate_crcs, whole=self.cfg.skip_corrupt,
                                          depth=self.cfg.matches is not None, file=f)
        if count != ref.samples:
            raise ShardError(f"holds {count} samples but the manifest lists {ref.samples}", ref.path)
        return {want[o]: payload for o, payload in found.items()}

    def batch(self, begin: int, stop: int) -> dict:
        s, cfg = self.s, self.cfg
        positions = local_to_global(np.arange(begin, stop), s.rank, s.world_size)
        wins = self.plan.window_of(positions)
        for w in list(self.loaded):
            if w < wins[0]:
                del self.loaded[w]
        for w in np.unique(wins):
            if int(w) not in self.loaded:
                self._load(int(w))
        items = [(int(p), self.loaded[int(w)][int(p)]) for p, w in zip(positions, wins)]
        present = [(p, it) for p, it in items if it is not None]
        if not present:
            return self._emit([], [], begin, stop)
        if self.size is not None:
            H, W = self.size
        else:
            K0 = present[0][1][1]["K"]
            H, W = int(K0["height"]), int(K0["width"])
        n = len(present)
        # In a worker, the images go straight into shared memory, a buffer of the worker's
        # ring (see .ring): the DataLoader then passes a handle to the main process instead of
        # copying the pixels once more.
        slot = None
        if self.buffers is not None:
            flat, slot = self.buffers.take(2 * n * 3 * H * W)
            pair = flat.view(2, n, 3, H, W)
        else:
            pair = torch.empty((2, n, 3, H, W), dtype=torch.uint8)
        cur, des = pair[0].numpy(), pair[1].numpy()
        matches = None if cfg.matches is None else np.empty((n, cfg.matches[0] * cfg.matches[1], 2), np.float32)
        for i, (p, (unit, rec, payloads)) in enumerate(present):
            k = rec["K"]
            if self.size is None and (int(k["height"]), int(k["width"])) != (H, W):
                raise UserError(
                    "images of different sizes meet in one batch; set the loader's image_size",
                    s.snapshot.shards[unit.source][unit.shard].path,
                )
            rng = None
            if cfg.augment is not None:
                rng = sample_rng(cfg.seed, self.epoch, unit.source, rec["index"], unit.occurrence)
            path = s.snapshot.shards[unit.source][unit.shard].path
            try:
                K = decode_sample(rec, payloads, self.size, cfg.augment, rng, cur[i], des[i], path)
            except ShardError as exc:  # an image that passed the CRC but does not decode
                if not cfg.skip_corrupt:
                    raise
                self.new_bad.append(str(exc))
                present[i] = None
                continue
            if cfg.matches is not None:
                try:
                    matches[i] = sample_matches(rec, payloads[2], payloads[3], K, cfg.matches)
                except ValueError as exc:  # a depth message of the wrong size or encoding
                    if not cfg.skip_corrupt:
                        raise ShardError(f"sample {rec.get('index')}: {exc}", path) from None
                    self.new_bad.append(f"{path}: sample {rec.get('index')}: {exc}")
                    present[i] = None
                    continue
            present[i] = (p, (unit, rec, K))
        keep = [i for i, it in enumerate(present) if it is not None]
        if len(keep) < n:  # each sample is decoded by one worker only, so this is consistent
            present = [present[i] for i in keep]
            pair = pair[:, keep]
            matches = None if matches is None else matches[keep]
        out = self._emit(present, [pair[0], pair[1]] if present else [], begin, stop)
        if matches is not None:
            out["match_xy"] = matches
        if slot is not None:
            out["ring_slot"] = slot
        return out

    def _emit(self, present, images, begin, stop) -> dict:
        n = len(present)
        recs = [it[1] for _p, it in present]
        if images:
            cur, des = images
        else:
            H, W = self.size or (0, 0)
            cur = des = torch.zeros((0, 3, H, W), dtype=torch.uint8)
        corrupt, self.new_corrupt = self.new_corrupt, []
        bad, self.new_bad = self.new_bad, []
        # Small arrays travel as numpy (pickled inline); a tensor would get a shared-memory
        # segment and a file descriptor of its own. StreamLoader makes them tensors.
        return {
            "current": cur,
            "desired": des,
            "K": np.stack([it[2].K for _p, it in present]).astype(np.float32) if n else np.zeros((0, 3, 3), np.float32),
            "d_star": np.array([r["d_star"] for r in recs], dtype=np.float32),
            "label": np.array([r["label"] for r in recs], dtype=np.float32).reshape(n, 6),
            "index": np.array([r["index"] for r in recs], dtype=np.int64),
            "source": np.array([it[0].source for _p, it in present], dtype=np.int64),
            "position": np.array([p for p, _it in present], dtype=np.int64),
            "sample_id": [r["sample_id"] for r in recs],
            "scene_id": [r.get("scene_id", "") for r in recs],
            "split": [r["split"] for r in recs],
            "epoch": self.epoch,
            "block": (begin, stop),
            "skipped": (stop - begin) - n,
            "corrupt": corrupt,
            "bad_samples": bad,
        }
