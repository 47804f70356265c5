"""One sample's payloads to model inputs: decode, resize (adjusting K), augment.

PNGs of the kind the generator writes (every row SUB-filtered) are decoded by inflating them
and summing along the rows straight into the batch's RGB planes (:func:`cnsdata.png.sub_png_rows`),
2.4x faster than OpenCV; other PNGs and JPEGs go through ``cv2.imdecode``.

Only what training needs is decoded: the ``/sample`` record (already JSON-parsed by the
shard reader) and the two ``foxglove.CompressedImage`` payloads; calibration and transform
messages are skipped (K is in the record).
"""

from __future__ import annotations

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from cnsdata.errors import ShardError
from cnsdata.geometry import Intrinsics
from cnsdata.png import sub_png_rows, unfilter_sub

from .augment import AugmentConfig, augment_image


def _decode(data: bytes) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(rows, bgr) of encoded image bytes: ``rows``, the still-filtered pixels of a png of the
    generator's kind (:func:`cnsdata.png.sub_png_rows`), or else ``bgr`` from OpenCV; both None
    when the image does not decode."""
    try:
        rows = sub_png_rows(data)
    except ValueError:  # that kind of png, damaged
        return None, None
    if rows is not None:
        return rows, None
    return None, cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear otherwise. OpenCV maps pixel
    centres to pixel centres, which is the scaling :meth:`Intrinsics.scaled` assumes."""
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img
    interp = cv2.INTER_AREA if (height <= h and width <= w) else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def _split_writes_in_place() -> bool:
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    out = np.zeros((3, 2, 3), np.uint8)
    cv2.split(img, [out[2], out[1], out[0]])
    return np.array_equal(out, img.transpose(2, 0, 1)[::-1])


_SPLIT_IN_PLACE = _split_writes_in_place()


def to_planes(bgr: np.ndarray, out: np.ndarray) -> None:
    """uint8 BGR [H, W, 3] into ``out``, uint8 RGB [3, H, W]. ``cv2.split`` writes straight into
    the three planes of ``out`` (3x faster than a strided numpy copy), which is checked once
    at import; otherwise numpy copies."""
    if _SPLIT_IN_PLACE:
        cv2.split(bgr, [out[2], out[1], out[0]])
    else:
        out[...] = bgr.transpose(2, 0, 1)[::-1]


def decode_sample(
    rec: dict,
    payloads: tuple[bytes, bytes],
    size: tuple[int, int] | None,
    augment: AugmentConfig | None,
    rng: np.random.Generator | None,
    out_current: np.ndarray,
    out_desired: np.ndarray,
    path,
) -> Intrinsics:
    """Decode both images into ``out_current`` / ``out_desired`` (uint8 RGB [3, H, W] views
    into the batch) and return K for the output resolution."""
    K = Intrinsics.from_dict(rec["K"])
    for payload, out, role in ((payloads[0], out_current, "current"), (payloads[1], out_desired, "desired")):
        rows, bgr = _decode(CompressedImage.FromString(payload).data)
        if rows is None and bgr is None:
            raise ShardError(f"sample {rec.get('index')}: the {role} image does not decode", path)
        h, w = (rows if bgr is None else bgr).shape[:2]
        if (h, w) != (K.height, K.width):
            raise ShardError(f"sample {rec.get('index')}: {role} image is {w} x {h}, its K says {K.width} x {K.height}", path)
        if rows is not None:
            if size is None and augment is None:
                unfilter_sub(rows, out.transpose(1, 2, 0))  # straight into the RGB planes of the batch
                continue
            bgr = np.empty(rows.shape, np.uint8)
            unfilter_sub(rows, bgr[..., ::-1])
        if size is not None:
            bgr = resize(bgr, *size)
        if augment is not None:
            bgr = augment_image(bgr, augment, rng)
        to_planes(bgr, out)
    return K if size is None else K.scaled(size[1], size[0])
