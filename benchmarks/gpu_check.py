"""The accelerator check (issue 17): EGL rendering, CUDA mixed precision, training and inference
speed, the paper recipe's cost, in one bounded run that writes one JSON file and one markdown file.

    .venv/bin/python benchmarks/gpu_check.py --out results/gpu-check         # the full check
    .venv/bin/python benchmarks/gpu_check.py --quick --out /tmp/gpu-check    # smoke test, small sizes
    .venv/bin/python benchmarks/gpu_check.py --sections egl,render --out DIR # some sections only

Sections, in run order (each has its own time budget, records its own seconds, and records an
exception as a string instead of ending the run; the whole run stops at ``--hard-cap`` seconds,
420 by default, writing what it has):

- ``env``: the machine, torch / CUDA / pybullet versions, CUDA start-up time.
- ``egl``: pybullet's EGL plugin loads (GL vendor and renderer as the plugin prints them; a
  software rasteriser such as llvmpipe is reported as such); the exact-pinhole marker check of
  tests/sim/test_render.py under TinyRenderer and under EGL (square and non-square images, off-centre
  principal points, 0.5 px tolerance: it measures the principal-point shift assumed for EGL in
  ``cnsdata.sim.render.PIXEL_SHIFT``); whether ``Renderer(engine="egl").load_scene`` survives a scene
  (pybullet 3.2.7's EGL plugin segfaulted on the vertex-array ground quad the renderer used to
  build; it is an OBJ file now).
- ``render``: ms per frame (rgb + segmentation, as the generator renders, and rgb only) of
  TinyRenderer and EGL on the same scenes and poses at each size; the mean absolute difference of
  their images and the share of pixels whose segmentation label agrees; an EGL run with a fresh
  renderer per scene at one size, whose images the reused renderer's must match (check
  ``egl_reused_renderer_matches_fresh``: under EGL, ``Renderer`` starts a new client per scene,
  since the plugin loses textures when bodies are removed; EGL's ``load_scene`` times include it).
- ``train``: samples/s of one optimiser step (forward, loss, backward, unscale, clip, AdamW) of the
  cpu-P and paper-P networks (and paper-P with a frozen ViT-B/16 backbone, the paper's setting) at
  each size under fp32 / bf16 / fp16 with the grad scaler; peak GPU memory; the largest batch that
  fits (fp16, doubling then bisecting until out of memory).
- ``inference``: frames per second of ``NeuralPolicy.act`` and of the bare forward pass at each
  size, fp32 / bf16 / fp16, against a camera's 30 FPS and the benchmark loop's 50 Hz (the paper
  says "real time" without a figure here).
- ``fit``: real ``cnstrain fit`` runs of tiny-P on a freshly generated tiny dataset (fp16 on CUDA,
  fp32 on the CPU): 2N steps uninterrupted, and a copy of that run cut back to its checkpoint N and
  resumed in a fresh process; the two must agree bit for bit (losses, weights, optimiser, scaler).
- ``ddp``: a one-rank process group (nccl on CUDA, gloo on the CPU) with an all-reduce and one
  DistributedDataParallel step of a small CNSNet.
- ``datagen``: pairs per second of the project's shard builder (paper data recipe) on all cores,
  one worker process per core, with TinyRenderer and with EGL.
- ``estimate``: the paper recipe's wall-clock (its steps and batch) from the measured step rate,
  the paper dataset's generation time from the measured rates, real-time verdicts.

Without CUDA (or EGL) the same command runs what the CPU can, at small sizes, prints one line
saying what it skipped and why, and exits 0. EGL, scene renders, shard builders, nccl and
``cnstrain fit`` run in child processes with timeouts, so a crash (pybullet 3.2.7's EGL plugin
segfaults on vertex-array meshes, which the renderer no longer builds) ends only that child, and
the EGL figures are those of the project's own ``Renderer``. ``--strict`` exits 1 when a check
failed or a section raised; ``--threads N`` sets this process's torch threads (1 by default with
--quick).

Expected run time on one H100 (docs/performance.md, "Accelerator check"): about 3-4 minutes; the
hard cap bounds it at 7.

This file is the entry point; the parts are in ``benchmarks/accelerator/``: ``plan`` (sections,
budgets, what each plan measures), ``runner`` (the sections in order, the hard cap, the JSON),
``children`` (the child processes), ``report`` (the markdown), ``util``, and ``sections/``, one
module a section (``env``, ``egl``, ``render``, ``train``, ``inference``, ``fit``, ``ddp``,
``datagen``, ``estimate``), with the children each one starts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # cnsdata, cnstrain; this folder is on the path

from accelerator.children import child_main  # noqa: E402  (the parts: benchmarks/accelerator/)
from accelerator.plan import HARD_CAP_S, SECTIONS  # noqa: E402
from accelerator.runner import Runner  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/gpu-check", help="directory for gpu_check.json and gpu_check.md")
    ap.add_argument("--quick", action="store_true", help="small sizes everywhere (the test's smoke run)")
    ap.add_argument("--sections", default="", help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--hard-cap", type=float, default=HARD_CAP_S,
                    help="seconds after which the run writes what it has and exits (default 420)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a check failed or a section raised")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch intra-op threads of this process (default: 1 with --quick, else torch's choice); "
                         "on a shared CPU 1 is steadier")
    ap.add_argument("--stall-in", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-args", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        from accelerator.sections import CHILDREN

        return child_main(CHILDREN[a.child], json.loads(a.child_args), a.child_out)
    unknown = [s for s in a.sections.split(",") if s.strip() and s.strip() not in SECTIONS]
    if unknown:
        ap.error(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    return Runner(a).run()


if __name__ == "__main__":
    sys.exit(main())
