"""Run a policy over a benchmark's episodes, in parallel (spawn processes, one renderer and
one policy per worker); results come back in episode order, so the output depends on the
manifest and the policy only (timings aside)."""

from __future__ import annotations

import multiprocessing as mp

from .bench import Benchmark, Episode, LoopConfig
from .loop import EpisodeResult, run_episode
from .policies import PolicySpec, build_policy

_WORKER: dict = {}


def _init_pool_worker(*args) -> None:
    from cnsdata.sim._pybullet import quiet_worker

    quiet_worker()  # results travel back through the pool; nothing for stdout
    _init_worker(*args)


def _init_worker(spec: PolicySpec, width: int, height: int, engine: str, threads: int | None = None) -> None:
    from cnsdata.sim.render import Renderer

    if threads is not None:  # one OpenCV thread: no oversubscription, and the same numerics in every mode
        import cv2

        cv2.setNumThreads(threads)

    _WORKER.clear()
    _WORKER["policy"] = build_policy(spec)
    _WORKER["renderer"] = Renderer(width, height, engine=engine)


def _run_one(args: tuple[dict, LoopConfig]) -> EpisodeResult:
    ep_dict, loop = args
    return run_episode(_WORKER["policy"], Episode.from_dict(ep_dict), _WORKER["renderer"], loop)


def evaluate(spec: PolicySpec, bench: Benchmark, workers: int = 2, loop: LoopConfig | None = None,
             episodes: list[int] | None = None, progress: bool = True, on_result=None) -> list[EpisodeResult]:
    """Results of ``spec`` on the episodes (indices, default all) of ``bench``, in order;
    ``on_result(result)`` is called with each as it finishes (cnstrain.evaluate.resume keeps it)."""
    from tqdm import tqdm

    loop = loop or bench.recipe.loop
    chosen = bench.episodes if episodes is None else [bench.episodes[i] for i in episodes]
    cam = bench.recipe.camera
    args = [(e.to_dict(), loop) for e in chosen]
    bar = tqdm(total=len(args), desc=f"eval {spec.label()} on {bench.name}", unit="episode",
               disable=not progress, dynamic_ncols=True)
    results = []
    try:
        if workers <= 1 or len(args) <= 1:
            _init_worker(spec, cam.width, cam.height, bench.recipe.renderer, 1)
            for a in args:
                results.append(_run_one(a))
                if on_result is not None:
                    on_result(results[-1])
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(args)), initializer=_init_pool_worker,
                          initargs=(spec, cam.width, cam.height, bench.recipe.renderer, 1)) as pool:
                for r in pool.imap(_run_one, args):
                    results.append(r)
                    if on_result is not None:
                        on_result(r)
                    bar.update(1)
    finally:
        bar.close()
        if "renderer" in _WORKER and (workers <= 1 or len(args) <= 1):
            _WORKER["renderer"].close()
            _WORKER.clear()
    return results
