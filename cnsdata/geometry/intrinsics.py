"""Pinhole intrinsics.

Pixel coordinates are continuous, with the top-left corner of the image at (0, 0) and the
centre of pixel (column i, row j) at (i + 0.5, j + 0.5); u grows to the right, v downwards.
A camera-frame point (X, Y, Z) (OpenCV frame: x right, y down, z forward) projects to
``u = fx X / Z + cx``, ``v = fy Y / Z + cy``. With this convention the canonical camera of the
paper (f = 512, c = 256, 512 x 512) has its principal point exactly at the image centre, and
resizing an image by a factor s scales fx, fy, cx and cy by s. OpenCV's keypoints put pixel
centres at integers: add 0.5 to convert them to this convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CANONICAL_SIZE = 512
"""Image side of the paper's canonical camera (pixels); its focal length equals the side."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def canonical(cls, size: int = CANONICAL_SIZE) -> "Intrinsics":
        """The paper's canonical camera at ``size`` x ``size`` pixels, same field of view.

        f = size and c = size / 2: at 512 this is f = 512, c = 256; at 128, f = 128, c = 64.
        The horizontal field of view is 2 atan(1/2), about 53.13 degrees, at every size.
        """
        return cls(float(size), float(size), size / 2.0, size / 2.0, int(size), int(size))

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera after resizing its image to ``width`` x ``height`` pixels."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points [N, 3] (metres) to pixels [N, 2]."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)

    def normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels [N, 2] to normalised image coordinates [N, 2] (x = X / Z, y = Y / Z)."""
        uv = np.asarray(pixels, dtype=np.float64)
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (
            float(np.degrees(np.arctan(self.cx / self.fx) + np.arctan((self.width - self.cx) / self.fx))),
            float(np.degrees(np.arctan(self.cy / self.fy) + np.arctan((self.height - self.cy) / self.fy))),
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
