"""Data recipes: one TOML file fully determines a dataset (``cnsdata generate RECIPE``).

Sections: top-level keys (name, seed, scene_scale, renderer), ``[camera]``, ``[output]``,
``[scene]`` (with ``[scene.textures]``) and ``[poses]``. Unknown keys, wrong types and
out-of-range values are errors naming the key and the file. See recipes/data/*.toml.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

from ..config import apply_overrides, from_dict, optional_key, read_toml, recipe_hash, to_dict
from ..sim.camera import CameraConfig
from ..sim.sampling import PoseConfig
from ..sim.scene import SceneConfig


@dataclass(frozen=True)
class OutputConfig:
    """What is written and how it is cut into shards."""

    codec: Literal["png", "jpeg"] = "png"
    """Image codec inside foxglove.CompressedImage."""
    jpeg_quality: int = 95
    """JPEG quality (1-100) when codec = "jpeg"."""
    store_depth: bool = False
    """Also store both images' depth as foxglove.RawImage: what the training loader computes
    ground-truth correspondences from (``[loss] matching``)."""
    depth_encoding: Literal["32FC1", "16UC1"] = optional_key("32FC1")
    """Depth as 32-bit float metres, or 16-bit unsigned millimetres (ROS convention; depths
    up to 65.5 m, a sixth of the size once compressed)."""
    depth_stride: int = optional_key(1)
    """Keep every ``depth_stride``-th depth pixel along each axis (the pixel at the centre of
    each stride x stride cell): enough for patch-level correspondences at a fraction of the
    size. Must divide the image width and height."""
    samples_per_scene: int = 4
    """Consecutive samples that share one scene (each with its own pose pair)."""
    samples_per_shard: int = 64
    """Samples in one shard; a multiple of samples_per_scene, so no scene spans two shards."""
    num_shards: int = 4
    """Shards in the dataset."""

    def __post_init__(self):
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if not 1 <= self.depth_stride <= 64:
            raise ValueError(f"depth_stride must be in [1, 64], got {self.depth_stride}")
        if self.samples_per_scene < 1 or self.samples_per_shard < 1 or self.num_shards < 1:
            raise ValueError("samples_per_scene, samples_per_shard and num_shards must be at least 1")
        if self.samples_per_shard % self.samples_per_scene:
            raise ValueError(
                f"samples_per_shard ({self.samples_per_shard}) must be a multiple of samples_per_scene ({self.samples_per_scene})"
            )


@dataclass(frozen=True)
class DataRecipe:
    """A dataset, fully determined (with the code's version) by these values."""

    name: str = "dataset"
    """A name for the dataset (shown by inspect)."""
    seed: int = 0
    """Root seed: every draw derives from (seed, purpose, scene or sample index)."""
    scene_scale: float = 1.0
    """Multiplies every distance (object sizes, placement, camera radii): the scene scale d*
    of the world relative to the unit world."""
    renderer: Literal["tiny", "egl"] = "tiny"
    """pybullet's CPU TinyRenderer, or the EGL plugin on a GPU machine (their images differ)."""
    split_weights: tuple[float, float, float] = (0.9, 0.1, 0.0)
    """Probabilities that a scene is a train, val or test scene; a scene only uses meshes of its
    own split (the catalog assigns mesh splits by a hash of the mesh id)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)

    def __post_init__(self):
        s = self.output.depth_stride
        if self.camera.width % s or self.camera.height % s:
            raise ValueError(f"output.depth_stride ({s}) must divide the image size "
                             f"{self.camera.width} x {self.camera.height}")
        if not self.scene_scale > 0:
            raise ValueError(f"scene_scale must be positive, got {self.scene_scale}")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        w = self.split_weights
        if min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"split_weights must be non-negative with a positive sum, got {w}")

    @property
    def num_samples(self) -> int:
        return self.output.num_shards * self.output.samples_per_shard

    @property
    def hash(self) -> str:
        return recipe_hash(self)

    def to_dict(self) -> dict:
        return to_dict(self)


def load_data_recipe(path: str | Path, overrides: dict | None = None, sets: Sequence[str] = ()) -> DataRecipe:
    """Read a data recipe TOML file into a :class:`DataRecipe`: ``overrides``, a table, is
    merged over the file's (for code), then ``sets``, ``key.path=value`` strings as ``--set``
    gives them, are applied."""
    data = read_toml(path)
    if overrides:
        from ..config import deep_merge

        data = deep_merge(data, overrides)
    return from_dict(DataRecipe, apply_overrides(data, sets), path)


def recipe_from_dict(d: dict, source: str = "dataset.json") -> DataRecipe:
    return from_dict(DataRecipe, d, source)
