"""Drawing a scene and its visible pose pairs, and the one seed scheme every draw follows.

Used by the datasets (``cnsdata generate``), DAgger episodes (:mod:`cnsdata.dataset.dagger`), the
benchmark episode sets (``cnstrain.evaluate.bench``) and ``cnsdata preview``.

**The seed scheme.** Every random draw has its own generator,
``rng_for(root, purpose, *path, attempt=a)`` =
``default_rng(SeedSequence(root, spawn_key=(PURPOSES[purpose], *path[, a])))``: a pure
function of a root seed, a named purpose and an index path (the attempt number is appended
only when it is not 0), so a draw never depends on what was drawn before it or elsewhere. The
callers' roots and paths:

=================  ===========================  ==============================================
purpose            root                         path
=================  ===========================  ==============================================
``split``          data recipe seed             scene index (DAgger: w * INDEX_STRIDE + n)
``scene``          data recipe seed             scene index, attempt
``poses``          data recipe seed             sample index, attempt
``focal``          data recipe seed             sample index
``dagger``         ``[dagger] seed``            worker w, episode n: one generator for the
                                                episode's focal scale, scenes and poses, in
                                                that order, redraws included
``bench-scene``    bench recipe seed            episode index
``bench-poses``    bench recipe seed            episode index
``preview-scene``  ``[seed, pair index]``       (none)
``preview-poses``  ``[seed, pair index]``       (none)
=================  ===========================  ==============================================

The purpose codes are frozen: each is part of the bytes of existing datasets and committed
benchmark manifests (they differ between the dataset, benchmark and preview families, whose
draws never meet, so equal codes there are harmless). A new kind of draw takes a new purpose.

**Drawing.** :func:`draw_scene` assembles a scene and loads it into the renderer;
:func:`draw_pair` finds a desired/current pose pair from which both images see the scene
(:func:`~cnsdata.sim.sampling.sample_visible_pair`) and its scene scale d*; :func:`redraw_scenes`
retries a scene, up to :data:`SCENE_ATTEMPTS` times, while one of its pairs finds no view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, TypeVar

import numpy as np

from ..geometry import Intrinsics, invert_pose
from .catalog import SPLITS
from .sampling import PoseConfig, VisibilityError

PURPOSES = {
    # datasets and DAgger episodes
    "split": 1, "scene": 2, "poses": 3, "focal": 4, "dagger": 10,
    # benchmark episode sets
    "bench-scene": 1, "bench-poses": 2,
    # preview contact sheets
    "preview-scene": 0, "preview-poses": 1,
}
"""Purpose name -> the first element of the generator's spawn key (frozen, see above)."""

SCENE_ATTEMPTS = 8
"""Scenes drawn at most when one of their pairs finds no visible pose pair."""

T = TypeVar("T")


def rng_for(root, purpose: str, *path: int, attempt: int = 0) -> np.random.Generator:
    """The generator of one draw: a pure function of (root, purpose, path[, attempt])."""
    key = (PURPOSES[purpose], *(int(i) for i in path)) + ((int(attempt),) if attempt else ())
    return np.random.default_rng(np.random.SeedSequence(root, spawn_key=key))


def scene_split(seed: int, split_weights, scene_index: int) -> str:
    """The split (train, val or test) of scene ``scene_index``, drawn with ``split_weights``."""
    w = np.asarray(split_weights, dtype=np.float64)
    return SPLITS[int(rng_for(seed, "split", scene_index).choice(3, p=w / w.sum()))]


def scene_scale_of(T_world_des: np.ndarray, center) -> float:
    """d* of a pair: the depth of the scene centre in the desired camera (metres)."""
    return float((invert_pose(T_world_des) @ np.append(np.asarray(center, dtype=np.float64), 1.0))[2])


def draw_scene(rng: np.random.Generator, catalog, config, scene_scale: float, split: str, scene_id: str, renderer,
               catalogs: dict | None = None, times: dict | None = None):
    """Assemble a scene (:func:`~cnsdata.sim.scene.assemble_scene`) from ``rng`` and load it into
    ``renderer`` (with ``catalogs``, by default none: found by the names in the spec).

    ``times``, when given, has the seconds spent assembling and loading added to its
    ``"assemble"`` and ``"load"`` entries. Returns the :class:`~cnsdata.sim.scene.SceneSpec`."""
    from .scene import assemble_scene

    t0 = time.perf_counter()
    spec = assemble_scene(rng, catalog, config, scene_scale, split, scene_id)
    t1 = time.perf_counter()
    renderer.load_scene(spec, catalogs)
    if times is not None:
        times["assemble"] = times.get("assemble", 0.0) + t1 - t0
        times["load"] = times.get("load", 0.0) + time.perf_counter() - t1
    return spec


@dataclass
class PosePair:
    """A desired/current camera pair that both see the scene."""

    T_world_des: np.ndarray
    T_world_cur: np.ndarray
    d_star: float
    """Depth of the scene centre in the desired camera (:func:`scene_scale_of`)."""
    desired: object
    """The desired view's RenderOutput."""
    current: object
    """The current view's RenderOutput."""
    rejections: dict
    """Counts of the redrawn poses by reason, and ``tries``."""


def draw_pair(renderer, spec, rng: np.random.Generator, poses: PoseConfig, K: Intrinsics,
              depth: bool = False) -> PosePair:
    """A visible pose pair of the loaded scene ``spec`` from ``rng`` (both views rendered with
    K, with depth when asked); raises :class:`~cnsdata.sim.sampling.VisibilityError` when none is
    found within the pose config's tries."""
    from .sampling import sample_visible_pair

    T_des, T_cur, (des, cur), rejections = sample_visible_pair(renderer, spec, rng, poses, K, depth=depth)
    return PosePair(T_des, T_cur, scene_scale_of(T_des, spec.center), des, cur, rejections)


class NoVisibleScene(VisibilityError):
    """Every one of :data:`SCENE_ATTEMPTS` scene draws had a pair without a visible pose."""

    def __init__(self, last: VisibilityError):
        super().__init__(str(last))
        self.last = last


def redraw_scenes(draw: Callable[[int], T], on_redraw: Callable[[VisibilityError], None] | None = None,
                  attempts: int = SCENE_ATTEMPTS) -> T:
    """``draw(attempt)`` for attempt = 0, 1, ...: the first result for which it raised no
    :class:`~cnsdata.sim.sampling.VisibilityError`. ``on_redraw`` is told of each failed attempt;
    after ``attempts`` failures :class:`NoVisibleScene` (holding the last error) is raised."""
    for attempt in range(attempts):
        try:
            return draw(attempt)
        except VisibilityError as exc:
            last = exc
            if on_redraw is not None:
                on_redraw(exc)
    raise NoVisibleScene(last)
