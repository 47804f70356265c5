"""Photometric augmentations, seeded per sample so they replay exactly on resume.

Each sample's generator is a pure function of (seed, epoch, source, dataset index,
occurrence) through numpy's SeedSequence: the same sample gets the same augmentation in the
same epoch whatever rank or worker decodes it, and different ones in other epochs. The two
images of a pair draw independently (lighting may differ between them at test time). Only
colours change, never geometry, so K and the label stay valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PURPOSE_AUGMENT = 103


@dataclass(frozen=True)
class AugmentConfig:
    """Strengths of each augmentation; 0 turns one off."""

    brightness: float = 0.2
    """Pixel values scaled by a factor drawn uniformly in [1 - b, 1 + b]."""
    contrast: float = 0.2
    """Deviation from the image mean scaled by a factor in [1 - c, 1 + c]."""
    saturation: float = 0.2
    """Deviation from the per-pixel grey scaled by a factor in [1 - s, 1 + s]."""
    noise_std: float = 4.0
    """Additive Gaussian noise, standard deviation drawn uniformly in [0, noise_std] (uint8 levels)."""
    blur_prob: float = 0.2
    """Probability of a Gaussian blur."""
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    """Blur standard deviation range in pixels (of the output resolution)."""

    def __post_init__(self):
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {v}")
        if self.noise_std < 0:
            raise ValueError(f"augment.noise_std must be >= 0, got {self.noise_std}")
        if not 0.0 <= self.blur_prob <= 1.0:
            raise ValueError(f"augment.blur_prob must be in [0, 1], got {self.blur_prob}")
        lo, hi = self.blur_sigma
        if not 0.0 < lo <= hi:
            raise ValueError(f"augment.blur_sigma must satisfy 0 < low <= high, got {self.blur_sigma}")


def sample_rng(seed: int, epoch: int, source: int, index: int, occurrence: int) -> np.random.Generator:
    """The generator of one sample's augmentation in one epoch."""
    key = (PURPOSE_AUGMENT, int(epoch), int(source), int(index), int(occurrence))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))


def augment_image(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Colour jitter, noise and blur of one uint8 image [H, W, 3] (any channel order: every
    operation treats the channels alike); returns a new uint8 [H, W, 3]."""
    b, c, s = (1.0 + rng.uniform(-v, v) for v in (cfg.brightness, cfg.contrast, cfg.saturation))
    noise = rng.uniform(0.0, cfg.noise_std)
    blur = rng.uniform() < cfg.blur_prob
    sigma = rng.uniform(*cfg.blur_sigma)
    f = img.astype(np.float32) * np.float32(b)
    if cfg.contrast:
        f = (f - f.mean()) * np.float32(c) + f.mean()
    if cfg.saturation:
        grey = f.mean(axis=2, keepdims=True)
        f = grey + (f - grey) * np.float32(s)
    if noise > 0:
        f += rng.standard_normal(f.shape, dtype=np.float32) * np.float32(noise)
    if blur:
        f = cv2.GaussianBlur(f, (0, 0), sigmaX=sigma)
    return np.clip(np.rint(f), 0, 255).astype(np.uint8)
