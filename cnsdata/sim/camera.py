"""The pinhole camera of a pair: image size, focal length as a multiple of the canonical one.

One type, :class:`Camera`, holds what every camera of the project shares: the image size, its
validation, the focal-scale range check and :meth:`Camera.intrinsics` (principal point at the
image centre, f = width * focal_scale: a focal scale of 1 is the canonical camera, whose field
of view is the same at every resolution). Recipes differ only in how they write the focal
scale, so each has a thin subclass that declares that one field:

- :class:`CameraConfig` (data recipes, ``[camera]``): a range ``(low, high)`` drawn per sample;
  its nominal K is the canonical camera's, the one labels are written for.
- :class:`BenchCamera` (bench recipes, ``[camera]``): one value, the K of every episode.

The field's shape is part of the stored recipes (dataset and benchmark manifests, their
hashes), which is why it is not one field of one shape.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from ..geometry import Intrinsics

MIN_SIDE, MAX_SIDE = 16, 4096
MIN_FOCAL_SCALE, MAX_FOCAL_SCALE = 0.1, 10.0


@dataclass(frozen=True)
class Camera(ABC):
    """The camera that renders both images of a pair (principal point at the image centre)."""

    width: int = 128
    """Image width in pixels."""
    height: int = 128
    """Image height in pixels."""

    def __post_init__(self):
        if not (MIN_SIDE <= self.width <= MAX_SIDE and MIN_SIDE <= self.height <= MAX_SIDE):
            raise ValueError(f"width and height must be in [{MIN_SIDE}, {MAX_SIDE}], got {self.width} x {self.height}")
        lo, hi = self.focal_range
        if not (MIN_FOCAL_SCALE <= lo <= hi <= MAX_FOCAL_SCALE):
            raise ValueError(f"focal_scale must satisfy {MIN_FOCAL_SCALE:g} <= low <= high <= {MAX_FOCAL_SCALE:g}, "
                             f"got {self.focal_scale}")

    @property
    @abstractmethod
    def focal_range(self) -> tuple[float, float]:
        """(low, high) of the focal scales this camera takes (each subclass says how it stores them)."""

    @property
    @abstractmethod
    def nominal_focal_scale(self) -> float:
        """The focal scale :meth:`intrinsics` uses when given none."""

    def intrinsics(self, focal_scale: float | None = None) -> Intrinsics:
        """K with f = width * ``focal_scale`` (default :attr:`nominal_focal_scale`), centred."""
        f = self.width * (self.nominal_focal_scale if focal_scale is None else focal_scale)
        return Intrinsics(f, f, self.width / 2.0, self.height / 2.0, self.width, self.height)


@dataclass(frozen=True)
class CameraConfig(Camera):
    """A data recipe's camera: the focal scale is drawn per sample from a range."""

    focal_scale: tuple[float, float] = (1.0, 1.0)
    """Focal length as a multiple of the same-field-of-view canonical camera's (f = width),
    drawn per sample uniformly in this range; (1, 1) is the canonical camera. The principal
    point is the image centre. Labels are always for the canonical camera."""

    @property
    def focal_range(self) -> tuple[float, float]:
        return self.focal_scale

    @property
    def nominal_focal_scale(self) -> float:
        return 1.0  # the canonical camera, whatever the range

    @property
    def canonical(self) -> bool:
        return self.focal_scale == (1.0, 1.0)


@dataclass(frozen=True)
class BenchCamera(Camera):
    """A benchmark's camera: one focal scale for every episode."""

    focal_scale: float = 1.0
    """f as a multiple of the same-field-of-view canonical camera's (f = width)."""

    @property
    def focal_range(self) -> tuple[float, float]:
        return (self.focal_scale, self.focal_scale)

    @property
    def nominal_focal_scale(self) -> float:
        return self.focal_scale
