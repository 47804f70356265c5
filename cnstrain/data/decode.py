"""One sample's payloads to model inputs: decode, resize (adjusting K), augment.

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

from .augment import AugmentConfig, augment_image


def decode_bgr(payload: bytes) -> np.ndarray | None:
    """A CompressedImage payload to uint8 BGR [H, W, 3], or None if it does not decode."""
    data = CompressedImage.FromString(payload).data
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear otherwise. OpenCV maps pixel
    centres to pixel centres, which is the scaling :meth:`Intrinsics.scaled` assumes."""
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img
    interp = cv2.INTER_AREA if (height <= h and width <= w) else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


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
        bgr = decode_bgr(payload)
        if bgr is None:
            raise ShardError(f"sample {rec.get('index')}: the {role} image does not decode", path)
        if bgr.shape[:2] != (K.height, K.width):
            raise ShardError(
                f"sample {rec.get('index')}: {role} image is {bgr.shape[1]} x {bgr.shape[0]}, its K says {K.width} x {K.height}",
                path,
            )
        if size is not None:
            bgr = resize(bgr, *size)
        if augment is not None:
            bgr = augment_image(bgr, augment, rng)
        out[...] = bgr.transpose(2, 0, 1)[::-1]  # [H, W, BGR] -> [RGB, H, W]
    return K if size is None else K.scaled(size[1], size[0])
