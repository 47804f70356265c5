"""PNG for the shards' images: the project's encoder and the fast decoder for what it writes.

:func:`encode_png` writes 8-bit RGB with every row SUB-filtered (each byte minus the one a
pixel to its left) and the image data deflated by ISA-L at level 1: 3-4x faster than
OpenCV's encoder, smaller, and any PNG reader opens it. :func:`sub_png_rows` reads back that
kind of PNG (whoever wrote it) as an inflate and a running sum along each row
(:func:`unfilter_sub`), which the training loader writes straight into its RGB planes; any
other PNG is left to a general decoder (OpenCV). docs/performance.md has the figures.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHUNK = struct.Struct(">I4s")
_IHDR_RGB8 = (8, 2, 0, 0, 0)  # bit depth, truecolour, deflate, adaptive filtering, no interlace
_PNG_KNOWN = (b"IHDR", b"PLTE", b"IDAT", b"IEND")  # critical chunks (PLTE: a suggestion in RGB)


def sub_png_rows(data: bytes) -> np.ndarray | None:
    """The pixels of a PNG of the kind :func:`encode_png` writes (8-bit RGB, not interlaced,
    every row SUB-filtered), still filtered: uint8 [H, W, 3], each byte the difference to
    the one a pixel to its left. None for any other PNG (other filters or formats, unknown
    critical chunks, image data of another length than the header says) or other bytes: a
    general decoder takes those. ValueError for such a PNG that is damaged (a chunk CRC, a
    truncation, a broken deflate stream).

    Decoding this kind is an inflate (ISA-L) and a running sum along each row
    (:func:`unfilter_sub`) that can write straight into the loader's RGB planes: about 0.1 ms
    per 128 px image against 0.24 ms for OpenCV (docs/performance.md)."""
    from isal import isal_zlib

    if not data.startswith(PNG_SIGNATURE) or len(data) < 33:
        return None
    n, tag = _PNG_CHUNK.unpack_from(data, 8)
    if tag != b"IHDR" or n != 13:
        return None
    w, h, *kind = struct.unpack_from(">IIBBBBB", data, 16)
    if tuple(kind) != _IHDR_RGB8 or w == 0 or h == 0:
        return None
    pos, idat, mv, last = 8, [], memoryview(data), None
    while True:
        if pos + 12 > len(data):
            raise ValueError("png ends before its IEND chunk")
        n, tag = _PNG_CHUNK.unpack_from(data, pos)
        end = pos + 8 + n
        if end + 4 > len(data):
            raise ValueError(f"png chunk {tag!r} runs past the end")
        critical = tag[:1].isupper()
        if critical and (tag not in _PNG_KNOWN or (tag == b"IHDR" and pos != 8)):
            return None  # an unknown critical chunk or a second header: a general decoder decides
        if tag == b"IDAT" and idat and last != b"IDAT":
            return None  # image data split by another chunk: not what the spec allows
        if tag in (b"IHDR", b"IDAT", b"IEND"):
            (crc,) = struct.unpack_from(">I", data, end)
            if zlib.crc32(mv[pos + 8 : end], zlib.crc32(tag)) != crc:
                raise ValueError(f"png chunk {tag!r} fails its CRC")
        if tag == b"IDAT":
            idat.append(mv[pos + 8 : end])
        elif tag == b"IEND":
            break
        last, pos = tag, end + 4
    need = h * (3 * w + 1)
    inflate = isal_zlib.decompressobj()
    try:
        raw = inflate.decompress(b"".join(idat), need + 1)  # never more than the image needs
    except Exception as exc:  # isal raises its own error type for a broken stream
        raise ValueError(f"png image data do not inflate ({exc})") from None
    if len(raw) != need or not inflate.eof:
        return None  # more or less data than the header's size: a general decoder decides
    rows = np.frombuffer(raw, np.uint8).reshape(h, 3 * w + 1)
    if not (rows[:, 0] == 1).all():
        return None  # other row filters: a general decoder
    return rows[:, 1:].reshape(h, w, 3)


def unfilter_sub(rows: np.ndarray, out: np.ndarray) -> None:
    """Undo the SUB filter into ``out`` (uint8 [H, W, 3], any strides, e.g. a transposed view of
    [3, H, W] planes): each byte is the sum of its row's bytes up to it, modulo 256."""
    np.cumsum(rows, axis=1, dtype=np.uint8, out=out)


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def encode_png(rgb: np.ndarray) -> bytes:
    """uint8 RGB [H, W, 3] -> an 8-bit RGB PNG: every row SUB-filtered (each byte minus the
    one a pixel to its left), deflated by ISA-L at level 1.

    On rendered images this is 3-4x faster than OpenCV's encoder with zlib (0.15 against
    0.42 ms at 128 px, 1.7 against 6.9 ms at 512 px), about 6 % smaller, and decodes about
    10 % faster (docs/performance.md). Deterministic on a machine; ISA-L picks CPU-specific
    kernels at run time, which a public comparison found to give the same bytes on SSE4.2,
    AVX and AVX2 hosts and different ones on CPUs without SSE4.2 (docs/data-format.md).
    """
    from isal import isal_zlib

    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"encode_png takes uint8 [H, W, 3], got {a.dtype} {a.shape}")
    h, w, _ = a.shape
    if h == 0 or w == 0:
        raise ValueError(f"encode_png needs at least one pixel, got {w} x {h}")
    rows = a.reshape(h, w * 3)
    filtered = np.empty((h, w * 3 + 1), np.uint8)
    filtered[:, 0] = 1  # filter type SUB
    filtered[:, 1:4] = rows[:, :3]
    np.subtract(rows[:, 3:], rows[:, :-3], out=filtered[:, 4:])  # modulo 256
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, truecolour, deflate, no interlace
    return (PNG_SIGNATURE + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", isal_zlib.compress(filtered, 1))
            + _png_chunk(b"IEND", b""))
