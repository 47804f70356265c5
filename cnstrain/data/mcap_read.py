"""A lean MCAP reader for the training hot path: the three messages a batch needs, nothing else.

The ``mcap`` library builds a Python object per record; at ~12 messages per sample that costs
about as much as decoding a 128 px image pair. This reader walks the data section with
``struct`` (MCAP spec: https://mcap.dev/spec), decompresses each chunk once, checks its CRC,
and keeps only ``/sample`` records and the two ``/current/image`` and ``/desired/image``
payloads of the samples asked for. A sample is the group of consecutive messages sharing a
``log_time`` (the shard contract), exactly as :func:`cnsdata.shards.iter_raw_groups` groups
them; tests check both readers agree. Any structural problem is a :class:`ShardError` naming
the file.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import zlib
from pathlib import Path

from cnsdata.errors import ShardError

MAGIC = b"\x89MCAP0\r\n"
OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x04, 0x05, 0x06, 0x0F
TOPICS = {"/sample": 0, "/current/image": 1, "/desired/image": 2}

_record = struct.Struct("<BQ")  # opcode, content length
_chunk = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_message = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_u16, _u32, _u64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _decompress(kind: str, data: memoryview, size: int) -> bytes:
    if kind == "":
        return bytes(data)  # a copy: payloads must outlive the file mapping
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown chunk compression {kind!r}")


class _Walker:
    def __init__(self, want, validate_crcs: bool, images: bool = True):
        self.want, self.validate = want, validate_crcs
        self.last_slot = 2 if images else 0  # keep payloads of TOPICS slots up to this one
        self.topic_slot: dict[int, int] = {}  # channel id -> TOPICS slot, or -1 for others
        self.count = -1  # index of the current sample (a group of messages with one log_time)
        self.time = None
        self.group: list | None = None  # [sample json bytes, current payload, desired payload]
        self.found: dict[int, list] = {}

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
                    self.count += 1
                    self.group = None
                    if want is None or self.count in want:
                        self.group = self.found[self.count] = [None, None, None]
                if self.group is not None:
                    slot = topic_slot.get(cid)
                    if slot is None:
                        raise ValueError(f"message on channel {cid} before its channel record")
                    if 0 <= slot <= last_slot:
                        self.group[slot] = bytes(buf[body + 22 : pos])
            elif op == OP_CHANNEL:
                cid = _u16.unpack_from(buf, body)[0]
                n = _u32.unpack_from(buf, body + 4)[0]
                topic = bytes(buf[body + 8 : body + 8 + n]).decode()
                topic_slot[cid] = TOPICS.get(topic, -1)
            elif op == OP_CHUNK:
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


def read_pairs(path: str | Path, want: set[int] | None = None, validate_crcs: bool = True, images: bool = True):
    """Read one shard: ``(found, count)`` where ``found[i] = (record, (current, desired))``
    for each wanted sample position i (file order; all when ``want`` is None), ``record`` the
    parsed ``/sample`` JSON and the images their ``foxglove.CompressedImage`` payloads (None
    with ``images=False``), and ``count`` the number of samples in the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < len(MAGIC):
                raise ValueError("shorter than the MCAP magic")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:  # no copy of the file
                buf = memoryview(mm)
                try:
                    if buf[:8] != MAGIC:
                        raise ValueError("no MCAP magic")
                    w = _Walker(want, validate_crcs, images)
                    if not w.records(buf, 8, len(buf)):
                        raise ValueError("no data-end record (truncated file)")
                finally:
                    buf.release()
        found = {}
        for i, (rec, cur, des) in w.found.items():
            if rec is None or (images and (cur is None or des is None)):
                missing = [t for t, v in zip(TOPICS, (rec, cur, des)) if v is None]
                raise ValueError(f"sample {i} has no {', '.join(missing)} message")
            found[i] = (json.loads(rec), (cur, des))
        return found, w.count + 1
    except FileNotFoundError:
        raise ShardError("shard file is missing", path) from None
    except Exception as exc:  # struct, zstd, json and our own ValueErrors mean the same here
        raise ShardError(f"corrupt shard ({type(exc).__name__}: {exc})", path) from None
