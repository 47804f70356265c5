"""Contact sheets: image pairs side by side with a caption, tiled into one PNG.

Used by ``cnsdata preview`` (rendered pairs of a recipe) and by ``cnsdata inspect`` (pairs of
a dataset). Images are RGB uint8 [H, W, 3] (greyscale [H, W] is accepted); pairs of
different sizes are resized to the first pair's height.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..fileio import atomic_write_bytes


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"images must be [H, W, 3], got shape {img.shape}")
    return np.ascontiguousarray(img[..., :3])


def _fit_height(img: np.ndarray, h: int) -> np.ndarray:
    if img.shape[0] == h:
        return img
    w = max(1, round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _caption_strip(text: str, width: int, scale: float) -> np.ndarray:
    lines = text.split("\n") if text else [""]
    line_h = int(round(18 * scale)) + 4
    strip = np.full((line_h * len(lines) + 4, width, 3), 255, np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(strip, line, (4, line_h * (i + 1) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                    (20, 20, 20), 1, cv2.LINE_AA)
    return strip


def contact_sheet(pairs, out: str | Path | None = None, columns: int = 2, gap: int = 6,
                  labels: tuple[str, str] | None = None, title: str | None = None) -> np.ndarray:
    """Tile ``pairs`` (a list of ``(left, right, caption)``) into one RGB image; write it as
    PNG to ``out`` (atomically) when given, and return it [H, W, 3] uint8.

    ``labels`` (e.g. ``("current", "desired")``) are drawn in the corner of each image;
    ``caption`` may hold several lines separated by ``\\n``.
    """
    pairs = list(pairs)
    if not pairs:
        raise ValueError("contact_sheet needs at least one pair")
    h = _rgb(pairs[0][0]).shape[0]
    scale = max(0.6, min(1.6, h / 256))
    tiles = []
    for left, right, caption in pairs:
        a, b = _fit_height(_rgb(left), h).copy(), _fit_height(_rgb(right), h).copy()
        if labels:
            for img, lab in ((a, labels[0]), (b, labels[1])):
                cv2.putText(img, lab, (4, int(16 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, (0, 0, 0), 3,
                            cv2.LINE_AA)
                cv2.putText(img, lab, (4, int(16 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale,
                            (255, 255, 255), 1, cv2.LINE_AA)
        sep = np.full((h, 2, 3), 255, np.uint8)
        row = np.concatenate([a, sep, b], axis=1)
        tiles.append(np.concatenate([row, _caption_strip(str(caption), row.shape[1], scale)], axis=0))
    tile_h = max(t.shape[0] for t in tiles)
    tile_w = max(t.shape[1] for t in tiles)
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    top = 0
    head = None
    if title:
        head = _caption_strip(title, columns * (tile_w + gap) + gap, scale)
        top = head.shape[0]
    sheet = np.full((top + rows * (tile_h + gap) + gap, columns * (tile_w + gap) + gap, 3), 235, np.uint8)
    if head is not None:
        sheet[:top] = head
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = top + gap + r * (tile_h + gap), gap + c * (tile_w + gap)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
    if out is not None:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        if not ok:  # pragma: no cover
            raise RuntimeError("PNG encoding failed")
        atomic_write_bytes(Path(out), buf.tobytes())
    return sheet
