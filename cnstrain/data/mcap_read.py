"""A lean MCAP reader for the training hot path: the three messages a batch needs, nothing else.

The ``mcap`` library builds a Python object per record; at ~12 messages per sample that costs
about as much as decoding a 128 px image pair. This reader walks the data section with
``struct`` (MCAP spec: https://mcap.dev/spec), decompresses each chunk once, checks its CRC,
and keeps only ``/sample`` records and the two ``/current/image`` and ``/desired/image``
payloads of the samples asked for (and the two depth payloads, when asked: what
ground-truth correspondences are computed from). When only some samples are asked for (each loader worker
asks for its own), chunks that hold none of their messages are skipped undecompressed: the
message index records that follow each chunk give its messages' log times, and the summary
section gives the channels, so a worker of a multi-worker loader pays the decompression and
CRC of its own samples only (the writer ends a chunk after each sample). A sample is the
group of consecutive messages sharing a ``log_time`` (the shard contract), exactly as :func:`cnsdata.dataset.shards.iter_raw_groups` groups
them; tests check both readers agree. Any structural problem is a :class:`ShardError` naming
the file.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import struct
import threading
import zlib
from pathlib import Path

from cnsdata.errors import ShardError, UserError

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_DATA_END = 0x02, 0x04, 0x05, 0x06, 0x07, 0x0F
TOPICS = {"/sample": 0, "/current/image": 1, "/desired/image": 2, "/current/depth": 3, "/desired/depth": 4}

_record = struct.Struct("<BQ")  # opcode, content length
_chunk = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_message = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_u16, _u32, _u64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


_LOCAL = threading.local()


class _NoDepth(Exception):
    """A sample without the depth maps that were asked for (not corruption: a user error)."""


def _zstd():
    """One decompressor per thread (they are not thread-safe): making one allocates its
    context, which cost about as much as decompressing a 128 px sample's chunk."""
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        import zstandard

        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d


def _decompress(kind: str, data: memoryview, size: int) -> bytes:
    if kind == "":
        return bytes(data)  # a copy: payloads must outlive the file mapping
    if kind == "zstd":
        return _zstd().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown chunk compression {kind!r}")


class _NoIndex(Exception):
    """The file lacks what selective reading needs: read it whole instead."""


def _channel_topic(buf, body: int) -> tuple[int, str]:
    cid = _u16.unpack_from(buf, body)[0]
    n = _u32.unpack_from(buf, body + 4)[0]
    return cid, bytes(buf[body + 8 : body + 8 + n]).decode()


def _summary_channels(buf) -> dict[int, int]:
    """Channel id -> TOPICS slot from the summary section (footer -> summary start)."""
    end = len(buf) - len(MAGIC)
    foot = end - 9 - 20
    if foot < 8 or buf[foot] != OP_FOOTER or bytes(buf[end:]) != MAGIC:
        raise _NoIndex
    start = _u64.unpack_from(buf, foot + 9)[0]
    if not 8 <= start < foot:
        raise _NoIndex
    slots, pos = {}, start
    while pos < foot:
        op, length = _record.unpack_from(buf, pos)
        if op == OP_CHANNEL:
            cid, topic = _channel_topic(buf, pos + 9)
            slots[cid] = TOPICS.get(topic, -1)
        pos += 9 + length
    if 0 not in slots.values():
        raise _NoIndex
    return slots


class _Walker:
    def __init__(self, want, validate_crcs: bool, images: bool = True, depth: bool = False):
        self.want, self.validate = want, validate_crcs
        self.last_slot = 4 if depth else (2 if images else 0)  # keep payloads of TOPICS slots up to this one
        self.topic_slot: dict[int, int] = {}  # channel id -> TOPICS slot, or -1 for others
        self.count = -1  # index of the current sample (a group of messages with one log_time)
        self.time = None
        self.group: list | None = None  # [sample json, current, desired, current depth, desired depth]
        self.found: dict[int, list] = {}
        # Selective mode (set by select()): sample positions come from the message indexes,
        # keyed by log time, instead of from counting groups.
        self.time_pos: dict[int, int] | None = None
        self.sample_cids: set[int] = set()
        self.last_sample_time = -1

    def select(self, buf) -> None:
        """Prepare to skip chunks that hold no wanted sample (raises _NoIndex if it cannot)."""
        self.topic_slot = _summary_channels(buf)
        self.sample_cids = {c for c, slot in self.topic_slot.items() if slot == 0}
        self.time_pos = {}

    def _chunk_needed(self, buf, pos: int, end: int) -> bool:
        """In selective mode: read the message index records after a chunk (from ``pos``),
        number the samples they reveal, and say whether the chunk holds a wanted one."""
        times, sample_times = set(), []
        while pos + 9 <= end:
            op, length = _record.unpack_from(buf, pos)
            if op != OP_MESSAGE_INDEX:
                break
            body = pos + 9
            cid = _u16.unpack_from(buf, body)[0]
            n = _u32.unpack_from(buf, body + 2)[0] // 16
            entries = struct.unpack_from(f"<{2 * n}Q", buf, body + 6)
            ts = entries[0::2]
            times.update(ts)
            if cid in self.sample_cids:
                sample_times.extend(ts)
            pos = body + length
        if not times:
            raise _NoIndex  # a chunk without message indexes: count groups instead
        for t in sample_times:
            # Positions are file order; the index lists log times: they agree only while the
            # sample times increase (the shard contract). Otherwise count groups instead.
            if t <= self.last_sample_time:
                raise _NoIndex
            self.last_sample_time = t
            self.count += 1
            self.time_pos[t] = self.count
        want = self.want
        return any(self.time_pos.get(t, -1) in want for t in times)

    def records(self, buf, start: int, end: int) -> bool:
        """Walk the records in ``buf[start:end]``; True once the data-end record is met.
        The message branch is inlined: it runs a dozen times per sample."""
        unpack_record, unpack_message = _record.unpack_from, _message.unpack_from
        topic_slot, want, last_slot = self.topic_slot, self.want, self.last_slot
        pos = start
        while pos < end:
            if pos + 9 > end:
                raise ValueError("truncated record header")
            op, length = unpack_record(buf, pos)
            body, pos = pos + 9, pos + 9 + length
            if pos > end:
                raise ValueError(f"record of {length} bytes runs past the end")
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_message(buf, body)
                if log_time != self.time:
                    self.time = log_time
                    if self.time_pos is None:
                        self.count += 1
                        at = self.count
                    else:
                        at = self.time_pos.get(log_time, -1)
                    self.group = None
                    if want is None or at in want:
                        self.group = self.found.setdefault(at, [None, None, None, None, None])
                if self.group is not None:
                    slot = topic_slot.get(cid)
                    if slot is None:
                        raise ValueError(f"message on channel {cid} before its channel record")
                    if 0 <= slot <= last_slot:
                        self.group[slot] = bytes(buf[body + 22 : pos])
            elif op == OP_CHANNEL:
                cid, topic = _channel_topic(buf, body)
                topic_slot[cid] = TOPICS.get(topic, -1)
            elif op == OP_CHUNK:
                if self.time_pos is not None and not self._chunk_needed(buf, pos, end):
                    continue
                _t0, _t1, size, crc, n = _chunk.unpack_from(buf, body)
                kind = bytes(buf[body + 32 : body + 32 + n]).decode()
                dlen = _u64.unpack_from(buf, body + 32 + n)[0]
                d0 = body + 40 + n
                if d0 + dlen > pos:
                    raise ValueError("chunk data runs past its record")
                data = _decompress(kind, buf[d0 : d0 + dlen], size)
                if len(data) != size:
                    raise ValueError(f"chunk decompresses to {len(data)} bytes, expected {size}")
                if self.validate and crc != 0 and zlib.crc32(data) != crc:
                    raise ValueError("chunk CRC mismatch")
                self.records(data, 0, len(data))
            elif op == OP_DATA_END:
                return True
        return False


def read_pairs(path: str | Path, want: set[int] | None = None, validate_crcs: bool = True, images: bool = True,
               whole: bool = False, depth: bool = False, file=None):
    """Read one shard: ``(found, count)`` where ``found[i] = (record, (current, desired))``
    for each wanted sample position i (file order; all when ``want`` is None), ``record`` the
    parsed ``/sample`` JSON and the images their ``foxglove.CompressedImage`` payloads (None
    with ``images=False``), and ``count`` the number of samples in the file.

    With ``want``, chunks holding none of the wanted samples are skipped, so damage in them
    goes unseen; ``whole=True`` reads and checks every chunk anyway (the loader's skip-corrupt
    mode, whose decision to drop a shard must not depend on which samples a worker wants).
    With ``depth=True`` the payloads are ``(current, desired, current depth, desired depth)``
    (``foxglove.RawImage``), and a sample without depth is an error.

    ``file``: an open binary file of the shard to read instead of opening ``path`` (which then
    only names it in errors: a store shard's URL, read from its cached copy)."""
    if file is None:
        path = Path(path)
    try:
        with (contextlib.nullcontext(file) if file is not None else open(path, "rb")) as f:
            size = os.fstat(f.fileno()).st_size
            if size < len(MAGIC):
                raise ValueError("shorter than the MCAP magic")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:  # no copy of the file
                buf = memoryview(mm)
                try:
                    if buf[:8] != MAGIC:
                        raise ValueError("no MCAP magic")
                    w = _Walker(want, validate_crcs, images, depth)
                    if want is not None and not whole:
                        try:
                            w.select(buf)
                            if not w.records(buf, 8, len(buf)):
                                raise ValueError("no data-end record (truncated file)")
                        except _NoIndex:
                            w = _Walker(want, validate_crcs, images, depth)  # read it whole
                            if not w.records(buf, 8, len(buf)):
                                raise ValueError("no data-end record (truncated file)")
                    elif not w.records(buf, 8, len(buf)):
                        raise ValueError("no data-end record (truncated file)")
                finally:
                    buf.release()
        count = w.count + 1
        if want is not None and any(0 <= i < count and i not in w.found for i in want):
            missing = sorted(i for i in want if 0 <= i < count and i not in w.found)
            raise ValueError(f"sample {missing[0]} has no message")
        found = {}
        for i, (rec, cur, des, dcur, ddes) in w.found.items():
            if i < 0:
                continue
            if rec is None or (images and (cur is None or des is None)):
                missing = [t for t, v in zip(TOPICS, (rec, cur, des)) if v is None]
                raise ValueError(f"sample {i} has no {', '.join(missing)} message")
            if depth and (dcur is None or ddes is None):
                raise _NoDepth(i)
            found[i] = (json.loads(rec), (cur, des, dcur, ddes) if depth else (cur, des))
        return found, count
    except FileNotFoundError:
        raise ShardError("shard file is missing", path) from None
    except _NoDepth as exc:
        raise UserError(f"sample {exc.args[0]} has no depth, which ground-truth matches need "
                         "(build the dataset with output.store_depth = true)", path) from None
    except Exception as exc:  # struct, zstd, json and our own ValueErrors mean the same here
        raise ShardError(f"corrupt shard ({type(exc).__name__}: {exc})", path) from None
