"""Textures for the ground and the objects: procedural patterns and image files.

A texture is named by a :class:`TextureSpec`, a small serialisable value stored in the scene
spec, from which the same pixels can be made again:

- ``kind="procedural"``: one of :data:`PATTERNS` (value noise, checker, stripes, gradients,
  blobs, cells), every parameter (colours, frequencies, angles) drawn from ``seed``;
  :func:`make_texture` returns the image and :func:`texture_path` a cached PNG for pybullet.
- ``kind="pybullet_data"``: an image shipped in the installed ``pybullet_data`` package,
  ``path`` relative to its root (see :func:`pybullet_data_images`).
- ``kind="image"``: any image file, ``path`` absolute (from the folders a recipe names).

Procedural PNGs are cached in ``$CNSDATA_CACHE/textures`` (default
``$XDG_CACHE_HOME/cnsdata`` or ``~/.cache/cnsdata``), named by a hash of the spec, and written
atomically (temporary file, then rename) because several worker processes may race to make
the same texture.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError
from ..fileio import atomic_write_bytes, cache_dir, file_cache_key

PATTERNS = ("noise", "checker", "stripes", "gradient", "blobs", "cells")
"""Procedural pattern names, in the order :func:`sample_texture` indexes them."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tga")
"""Image files that pybullet's ``loadTexture`` (stb_image) reads."""

TEXTURE_KINDS = ("procedural", "pybullet_data", "image")

GENERATOR_VERSION = 3
"""Version of the procedural generator; part of every cache key, so a change to the
patterns never serves stale cached pixels. Bump it whenever a pattern's output changes."""


@dataclass(frozen=True)
class TextureConfig:
    """Where textures come from (recipe section ``[textures]``)."""

    procedural_weight: float = 0.7
    """Probability that a drawn texture is procedural rather than an image file (0..1).
    Ignored (taken as 1) when no image source is enabled."""
    pybullet_data_images: bool = True
    """Include the images shipped in ``pybullet_data`` among the image textures."""
    image_folders: tuple[str, ...] = ()
    """Extra folders of images (searched recursively for png/jpg/jpeg/bmp/tga)."""
    size: int = 256
    """Side of procedural textures in pixels (a power of two keeps GPU renderers happy)."""
    procedural_pool: int = 4096
    """Procedural seeds are drawn from [0, procedural_pool): this many textures per pattern, so
    that the on-disk cache is hit once warm (making one costs 1-40 ms, loading it ~1 ms)."""

    def __post_init__(self):
        if not (0.0 <= self.procedural_weight <= 1.0):
            raise ValueError(f"procedural_weight must be in [0, 1], got {self.procedural_weight}")
        if not isinstance(self.pybullet_data_images, bool):
            raise ValueError("pybullet_data_images must be a bool")
        if not isinstance(self.image_folders, tuple) or not all(isinstance(f, str) for f in self.image_folders):
            raise ValueError("image_folders must be a tuple of folder paths")
        if not (16 <= self.size <= 4096):
            raise ValueError(f"size must be in [16, 4096] pixels, got {self.size}")
        if not (1 <= self.procedural_pool <= 2**31):
            raise ValueError(f"procedural_pool must be in [1, 2**31], got {self.procedural_pool}")


@dataclass(frozen=True)
class TextureSpec:
    """One texture, serialisable: see the module docstring for the three kinds."""

    kind: str = "procedural"
    """"procedural", "pybullet_data" or "image"."""
    pattern: str = "noise"
    """Procedural pattern (one of :data:`PATTERNS`); unused for image kinds."""
    seed: int = 0
    """Seed of every procedural parameter; unused for image kinds."""
    size: int = 256
    """Side of a procedural texture in pixels."""
    path: str = ""
    """Image kinds: path relative to ``pybullet_data`` or absolute."""

    def __post_init__(self):
        if self.kind not in TEXTURE_KINDS:
            raise ValueError(f"kind must be one of {TEXTURE_KINDS}, got {self.kind!r}")
        if self.kind == "procedural" and self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if self.kind != "procedural" and not self.path:
            raise ValueError(f"a {self.kind} texture needs a path")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TextureSpec":
        return cls(str(d["kind"]), str(d.get("pattern", "noise")), int(d.get("seed", 0)),
                   int(d.get("size", 256)), str(d.get("path", "")))

    def key(self) -> str:
        """A short hash naming this texture (cache file name)."""
        blob = json.dumps({**self.to_dict(), "generator": GENERATOR_VERSION}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:20]


# --- procedural patterns -------------------------------------------------------------------


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """n colours [n, 3] in 0..1: a random hue family with varied value, sometimes greyscale."""
    base_h = rng.uniform(0, 180)
    hues = (base_h + rng.normal(0, 25, n) + rng.integers(0, 2, n) * rng.uniform(60, 120)) % 180
    sat = rng.uniform(0.0, 1.0) * rng.uniform(0.3, 1.0, n)
    val = rng.uniform(0.15, 1.0, n)
    hsv = np.stack([hues, sat * 255, val * 255], -1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float64) / 255.0


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(size) + 0.5) / size
    return np.meshgrid(t, t)  # x [H, W], y [H, W] in (0, 1)


def _value_noise(rng: np.random.Generator, size: int, octaves: int, base_cells: int) -> np.ndarray:
    """Fractal value noise in [0, 1], tileable, [size, size]."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        grid = rng.random((cells, cells))
        tiled = np.tile(grid, (3, 3))  # bicubic resize of a wrapped grid keeps the seam smooth
        big = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        out += amp * big[size:2 * size, size:2 * size]
        total += amp
        amp *= 0.5
        cells = min(cells * 2, size)
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-9)


def _colorize(t: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map t in [0, 1] through a piecewise-linear ramp of colours -> [H, W, 3] in 0..1."""
    xs = np.linspace(0.0, 1.0, len(colors))
    return np.stack([np.interp(t, xs, colors[:, c]) for c in range(3)], -1)


def _pattern_noise(rng, size):
    t = _value_noise(rng, size, octaves=int(rng.integers(2, 6)), base_cells=int(rng.choice([2, 4, 8])))
    return _colorize(t, _palette(rng, int(rng.integers(2, 5))))


def _pattern_checker(rng, size):
    x, y = _grid(size)
    n = int(rng.choice([2, 4, 8, 16]))
    cells = (np.floor(x * n) + np.floor(y * n)) % 2
    img = _colorize(cells, _palette(rng, 2))
    if rng.random() < 0.5:  # a little grain so flat cells still carry texture
        img += 0.08 * (_value_noise(rng, size, 3, 8)[..., None] - 0.5)
    return img


def _pattern_stripes(rng, size):
    x, y = _grid(size)
    # Integer wave numbers along x and y keep the pattern tileable at any angle.
    kx, ky = int(rng.integers(0, 9)), int(rng.integers(0, 9))
    if kx == 0 and ky == 0:
        kx = 4
    phase = 2 * np.pi * (kx * x + ky * y)
    wave = 0.5 + 0.5 * np.sin(phase)
    if rng.random() < 0.5:
        wave = (wave > rng.uniform(0.3, 0.7)).astype(np.float64)
    return _colorize(wave, _palette(rng, int(rng.integers(2, 4))))


def _pattern_gradient(rng, size):
    x, y = _grid(size)
    if rng.random() < 0.5:
        a = rng.uniform(0, 2 * np.pi)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (np.cos(a) * x + np.sin(a) * y))
    else:
        cx, cy = rng.random(2)
        dx = np.minimum(abs(x - cx), 1 - abs(x - cx))
        dy = np.minimum(abs(y - cy), 1 - abs(y - cy))
        t = np.clip(np.hypot(dx, dy) / 0.71, 0, 1)
    t += 0.05 * (_value_noise(rng, size, 2, 4) - 0.5)
    return _colorize(np.clip(t, 0, 1), _palette(rng, int(rng.integers(2, 5))))


def _half_res(fn):
    """Draw a pattern at half the size and upsample it: 4x cheaper for per-pixel loops whose
    shapes are smooth at that scale."""

    def wrapped(rng, size):
        small = fn(rng, max(8, size // 2))
        return cv2.resize(small, (size, size), interpolation=cv2.INTER_LINEAR)

    wrapped.__name__ = fn.__name__
    return wrapped


@_half_res
def _pattern_blobs(rng, size):
    colors = _palette(rng, int(rng.integers(3, 7)))
    img = np.tile(colors[0], (size, size, 1))
    x, y = _grid(size)
    for _ in range(int(rng.integers(8, 40))):
        cx, cy, r = rng.random(), rng.random(), rng.uniform(0.02, 0.2)
        sx, sy = rng.uniform(0.5, 1.5, 2)
        dx = np.minimum(abs(x - cx), 1 - abs(x - cx)) / sx
        dy = np.minimum(abs(y - cy), 1 - abs(y - cy)) / sy
        mask = np.clip((r - np.hypot(dx, dy)) / (0.15 * r) + 0.5, 0, 1)[..., None]
        img = img * (1 - mask) + colors[int(rng.integers(1, len(colors)))] * mask
    return img


def _pattern_cells(rng, size):
    n = int(rng.integers(6, 40))
    pts = rng.random((n, 2))
    x, y = _grid(size)
    best = np.full((size, size), np.inf)
    second = np.full((size, size), np.inf)
    label = np.zeros((size, size), dtype=np.int64)
    for i, (px, py) in enumerate(pts):
        dx = np.minimum(abs(x - px), 1 - abs(x - px))
        dy = np.minimum(abs(y - py), 1 - abs(y - py))
        d = np.hypot(dx, dy)
        closer = d < best
        second = np.where(closer, best, np.minimum(second, d))
        label = np.where(closer, i, label)
        best = np.minimum(best, d)
    colors = _palette(rng, n)
    img = colors[label]
    edge = np.clip((second - best) * size / 2.0, 0, 1)[..., None]  # dark seams between cells
    return img * (0.35 + 0.65 * edge)


_GENERATORS = {
    "noise": _pattern_noise,
    "checker": _pattern_checker,
    "stripes": _pattern_stripes,
    "gradient": _pattern_gradient,
    "blobs": _pattern_blobs,
    "cells": _pattern_cells,
}


def make_texture(spec: TextureSpec) -> np.ndarray:
    """The texture's pixels, uint8 [H, W, 3] RGB; deterministic in ``spec``.

    Image kinds are read from disk (a missing or unreadable file is a :class:`UserError`).
    """
    if spec.kind == "procedural":
        return _make_procedural(spec.pattern, spec.seed, spec.size).copy()
    path = resolve_image_path(spec)
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise UserError("cannot read texture image", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@lru_cache(maxsize=64)
def _make_procedural(pattern: str, seed: int, size: int) -> np.ndarray:
    # The pattern name is mixed into the seed so two patterns with one seed are unrelated.
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, PATTERNS.index(pattern)])
    img = _GENERATORS[pattern](rng, size)
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    out.setflags(write=False)
    return out


# --- files ---------------------------------------------------------------------------------


def resolve_image_path(spec: TextureSpec) -> str:
    """Absolute path of an image texture."""
    if spec.kind == "pybullet_data":
        import pybullet_data

        return str(Path(pybullet_data.getDataPath()) / spec.path)
    return spec.path


def texture_path(spec: TextureSpec, max_side: int | None = None) -> str:
    """A file pybullet can ``loadTexture``: the image itself, or the cached procedural PNG.

    With ``max_side``, an image texture larger than that is replaced by a cached copy shrunk
    to fit (area interpolation, aspect kept): decoding a 2048 x 2048 texture in the renderer
    costs tens of milliseconds (the renderer passes twice its image size).
    """
    if spec.kind != "procedural":
        path = resolve_image_path(spec)
        if not os.path.isfile(path):
            raise UserError("texture image not found", path)
        return _fitted(path, max_side) if max_side else path
    path = cache_dir() / "textures" / f"{spec.pattern}-{spec.key()}.png"
    if not path.is_file():
        from ..png import encode_png

        # The project's png: pybullet (stb_image) loads it in 1.2 ms against 1.5 ms for
        # OpenCV's default encoding, and it is 30 % smaller; the pixels are the same.
        atomic_write_bytes(path, encode_png(make_texture(spec)), durable=False)  # a cache entry
    return str(path)


def _fitted(path: str, max_side: int) -> str:
    """``path``, or a cached PNG copy of it shrunk so that its longer side is ``max_side``."""
    return _fitted_for(path, file_cache_key(path, max_side), max_side)


@lru_cache(maxsize=1024)
def _fitted_for(path: str, key: str, max_side: int) -> str:
    """The work of :func:`_fitted`, once per process and file version (``key``): deciding
    that a texture is small enough means decoding it, which the renderer would otherwise
    repeat at every scene that uses it."""
    out = cache_dir() / "textures" / f"fit{max_side}-{key[:24]}.png"
    if out.is_file():
        return str(out)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None or max(img.shape[:2]) <= max_side:
        return path  # small enough (or unreadable by OpenCV: pybullet gets the original)
    h, w = img.shape[:2]
    f = max_side / max(h, w)
    small = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", small)
    if not ok:  # pragma: no cover - OpenCV encodes what it decoded
        return path
    atomic_write_bytes(out, buf.tobytes(), durable=False)  # a cache entry
    return str(out)


# pybullet_data images that are heightmaps or robot decals are still fine as textures; only
# images stb_image cannot read (gif) and tiny ones are left out.
@lru_cache(maxsize=1)
def pybullet_data_images() -> tuple[str, ...]:
    """Images shipped in ``pybullet_data``, paths relative to its root, sorted."""
    import pybullet_data

    root = Path(pybullet_data.getDataPath())
    found = [p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.stat().st_size > 1024]
    return tuple(sorted(p.relative_to(root).as_posix() for p in found))


@lru_cache(maxsize=32)
def folder_images(folder: str) -> tuple[str, ...]:
    """Image files under ``folder`` (recursive), absolute paths, sorted; an empty or missing
    folder is a :class:`UserError`."""
    root = Path(folder).expanduser()
    if not root.is_dir():
        raise UserError("texture folder not found", folder)
    found = sorted(str(p.resolve()) for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not found:
        raise UserError("texture folder holds no png/jpg/bmp/tga image", folder)
    return tuple(found)


def image_sources(cfg: TextureConfig) -> list[TextureSpec]:
    """Every image texture ``cfg`` enables, as specs (in a fixed order)."""
    specs = []
    if cfg.pybullet_data_images:
        specs += [TextureSpec(kind="pybullet_data", path=p) for p in pybullet_data_images()]
    for folder in cfg.image_folders:
        specs += [TextureSpec(kind="image", path=p) for p in folder_images(folder)]
    return specs


def sample_texture(rng: np.random.Generator, cfg: TextureConfig) -> TextureSpec:
    """Draw one texture: procedural with probability ``cfg.procedural_weight``, else an image
    chosen uniformly among the enabled sources. Uses only ``rng``."""
    images = image_sources(cfg)
    procedural = rng.random() < cfg.procedural_weight
    if procedural or not images:
        pattern = PATTERNS[int(rng.integers(len(PATTERNS)))]
        return TextureSpec(kind="procedural", pattern=pattern, seed=int(rng.integers(cfg.procedural_pool)),
                           size=cfg.size)
    return images[int(rng.integers(len(images)))]
