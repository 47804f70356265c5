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
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import gc
import io
import json
import os
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cnsdata.fileio import atomic_write_text  # noqa: E402  (torch-free, imports nothing heavy)

SECTIONS = ("env", "egl", "render", "train", "inference", "fit", "ddp", "datagen", "estimate")
HARD_CAP_S = 420.0
SOFTWARE_GL = re.compile(r"llvmpipe|softpipe|swrast|software|swiftshader|lavapipe", re.I)
REALTIME_FPS = {"camera 30 FPS": 30.0, "benchmark loop 50 Hz": 50.0}
MARKER_TOLERANCE_PX = 0.5
NETWORKS = {
    # name: (recipe, frozen ViT-B/16 backbone with random weights instead of the small ViT)
    "cpu-P": ("recipes/experiments/train/cpu-P.toml", False),
    "paper-P": ("recipes/experiments/train/paper-P.toml", False),
    "paper-P+ViT-B/16": ("recipes/experiments/train/paper-P.toml", True),
}
# The quick fit uses a network small enough for seconds on a CPU (32 px, 2 x 2 patches).
QUICK_FIT_NET = [
    "model.image_size=32", "model.width=32", "model.depth=1", "model.heads=2",
    "model.matching_layers=['self','cross']", "model.anchors=2", "model.fine_width=8",
    "model.controller_width=32", "model.controller_depth=1", "train.batch_size=4",
]


# ------------------------------------------------------------------------------------ plans


@dataclasses.dataclass
class Plan:
    """What one run measures. ``gpu`` on a machine with CUDA, ``cpu`` without, ``quick`` for the
    smoke test (any machine)."""

    name: str
    budgets: dict
    render_sizes: tuple = (128, 224, 512)
    render_scenes: int = 8
    fresh_size: int = 128
    train_configs: tuple = ()
    train_batch: dict = dataclasses.field(default_factory=dict)  # net -> batch (default: the recipe's)
    train_min_s: float = 1.0
    train_max_steps: int = 50
    search_configs: tuple = ()
    search_cap: int = 4096
    search_cap_factor: int = 0  # > 0: cap the search at this many times the start batch
    infer_configs: tuple = ()
    infer_min_s: float = 0.6
    fit_quick: bool = False
    fit_half: int = 4
    datagen_size: int = 512
    datagen_samples_per_shard: int = 16
    datagen_shards_per_worker: int = 1
    datagen_workers: int = 0  # 0: one per core


BUDGETS_FULL = {"env": 15, "egl": 35, "render": 55, "train": 120, "inference": 50, "fit": 50, "ddp": 25,
                "datagen": 50, "estimate": 5}
BUDGETS_QUICK = {"env": 15, "egl": 30, "render": 30, "train": 30, "inference": 20, "fit": 45, "ddp": 20,
                 "datagen": 30, "estimate": 5}


def make_plan(quick: bool, cuda: bool) -> Plan:
    if quick:
        return Plan("quick", dict(BUDGETS_QUICK), render_sizes=(64,), render_scenes=2, fresh_size=64,
                    train_configs=(("cpu-P", 64),), train_batch={"cpu-P": 2},
                    train_min_s=0.2, train_max_steps=3, search_configs=(("cpu-P", 64),), search_cap_factor=4,
                    infer_configs=(("cpu-P", 64), ("paper-P", 64)), infer_min_s=0.2, fit_quick=True, fit_half=3,
                    datagen_size=64, datagen_samples_per_shard=4, datagen_workers=1)
    if cuda:
        configs = (("cpu-P", 224), ("cpu-P", 512), ("paper-P", 224), ("paper-P", 512), ("paper-P+ViT-B/16", 512))
        return Plan("gpu", dict(BUDGETS_FULL), train_configs=configs, search_configs=configs,
                    infer_configs=(("cpu-P", 224), ("cpu-P", 512), ("paper-P", 224), ("paper-P", 512),
                                   ("paper-P+ViT-B/16", 224), ("paper-P+ViT-B/16", 512)))
    # A CPU: the same code at sizes a CPU runs in seconds (the figures of docs/performance.md).
    return Plan("cpu", dict(BUDGETS_FULL), train_configs=(("cpu-P", 128), ("paper-P", 128)),
                train_batch={"cpu-P": 16, "paper-P": 4}, train_min_s=2.0, train_max_steps=5,
                search_configs=(("cpu-P", 128),), search_cap_factor=2,
                infer_configs=(("cpu-P", 128), ("cpu-P", 224), ("paper-P", 224), ("paper-P+ViT-B/16", 224)),
                infer_min_s=1.5)


# ------------------------------------------------------------------------------ small helpers


def now() -> float:
    return time.perf_counter()


def describe_exc(exc: BaseException) -> str:
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    where = [ln.strip() for ln in "".join(tb[-3:-1]).splitlines() if ln.strip().startswith("File")]
    text = f"{type(exc).__name__}: {exc}".strip()
    return text + (f" (at {where[-1]})" if where else "")


def rc_text(rc: int | None) -> str:
    if rc is None:
        return "did not finish"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


def tail(text: str, n: int = 600) -> str:
    text = (text or "").strip()
    return text[-n:]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fmt(x, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def cuda_status() -> tuple[bool, str | None]:
    """(usable, why not). Asks torch only: a CPU build has no CUDA whatever the machine has."""
    import torch

    if torch.version.cuda is None:
        return False, f"no CUDA: torch {torch.__version__} is a CPU build"
    try:
        if not torch.cuda.is_available() or torch.cuda.device_count() == 0:
            return False, f"no CUDA device visible to torch {torch.__version__} (driver, CUDA_VISIBLE_DEVICES?)"
    except Exception as e:  # a broken driver raises here
        return False, f"CUDA unusable: {describe_exc(e)}"
    return True, None


# ------------------------------------------------------------------------- child processes
#
# A child is this script with --child NAME: it writes its result JSON to --child-out as it
# goes, so a crash (EGL segfaults) or a timeout still leaves what was done before it.


class ChildResult:
    def __init__(self, rc, timed_out, seconds, stdout, stderr, result):
        self.rc, self.timed_out, self.seconds = rc, timed_out, seconds
        self.stdout, self.stderr, self.result = stdout, stderr, result

    @property
    def ok(self) -> bool:
        return self.rc == 0 and not self.timed_out

    def problem(self) -> str | None:
        if self.ok:
            return None
        if self.timed_out:
            return f"timed out after {self.seconds:.0f} s"
        err = self.result.get("error") if isinstance(self.result, dict) else None
        return f"{rc_text(self.rc)}" + (f": {err}" if err else f"; stderr: {tail(self.stderr, 300)!r}")


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill the child and what it started (its own session, made for it by start_new_session)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Children:
    """The child processes in flight, so the hard cap can end them. Their output goes to files
    (many children at once cannot block on full pipes)."""

    def __init__(self, tmp: Path):
        self.live: dict = {}
        self.lock = threading.Lock()
        self.tmp, self.n = tmp, 0

    def start(self, cmd, env=None, cwd=None) -> subprocess.Popen:
        with self.lock:
            self.n += 1
            base = self.tmp / f"proc-{self.n:03d}"
        logs = (open(f"{base}.out", "w+", errors="replace"), open(f"{base}.err", "w+", errors="replace"))
        proc = subprocess.Popen(cmd, stdout=logs[0], stderr=logs[1], stdin=subprocess.DEVNULL, start_new_session=True,
                                env=env, cwd=cwd or ROOT)
        with self.lock:
            self.live[proc] = logs
        return proc

    def wait(self, proc, timeout: float) -> tuple[str, str, bool]:
        try:
            proc.wait(timeout=max(1.0, timeout))
            timed_out = False
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            proc.wait()
            timed_out = True
        with self.lock:
            logs = self.live.pop(proc)
        texts = []
        for f in logs:
            f.seek(0)
            texts.append(f.read())
            f.close()
        return texts[0], texts[1], timed_out

    def kill_all(self) -> None:
        with self.lock:
            for proc in list(self.live):
                _kill_group(proc)


def child_cmd(name: str, args: dict, out: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--child", name, "--child-args", json.dumps(args),
            "--child-out", str(out)]


def run_cmd(children: Children, cmd, timeout: float, env=None) -> ChildResult:
    t0 = now()
    proc = children.start(cmd, env=env)
    out, err, timed_out = children.wait(proc, timeout)
    return ChildResult(proc.returncode, timed_out, now() - t0, out, err, {})


def read_child_out(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _flush_c_stdio() -> None:
    """The EGL plugin prints with C stdio, block-buffered into a pipe: flush it now."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except Exception:
        pass
    sys.stdout.flush()


def _marker_spec():
    from cnsdata.sim.scene import GroundSpec, LightSpec, SceneSpec

    light = LightSpec((0.3, 0.2, 0.9), (1.0, 1.0, 1.0), 2.0, 0.6, 0.6, 0.2, False)
    return SceneSpec("marker", "train", 1.0, (0.0, 0.0, 0.0), (), GroundSpec(1e-4, (0.5, 0.5, 0.5, 1.0)), light)


def marker_cameras():
    from cnsdata.geometry import Intrinsics

    # The cameras of tests/sim/test_render.py: wide with an off-centre principal point, tall and far
    # off-centre, square canonical.
    return [Intrinsics(80.0, 90.0, 40.3, 35.7, 96, 64), Intrinsics(120.0, 100.0, 20.0, 70.0, 64, 128),
            Intrinsics.canonical(128)]


def marker_check(engine: str, markers: int = 5) -> dict:
    """The exact-pinhole marker test of tests/sim/test_render.py, as a measurement: a small sphere at
    a known pixel and depth must be found (segmentation centroid, pixel centres at +0.5) within
    0.5 px of where the pinhole model puts it; the depth at its centre pixel within 0.3 radius of
    the front surface. The scene is the test's: a 0.1 mm ground quad and the markers."""
    from cnsdata.geometry import look_at
    from cnsdata.sim._pybullet import import_pybullet
    from cnsdata.sim.render import PIXEL_SHIFT, Renderer

    p = import_pybullet()
    spec = _marker_spec()
    rows = []
    for K in marker_cameras():
        rng = np.random.default_rng(K.width)
        T = look_at(np.array([0.3, -0.2, 0.5]), np.zeros(3))
        errs, depth_ok = [], []
        with Renderer(K.width, K.height, engine) as r:
            r.load_scene(spec)
            for _ in range(markers):
                uv = np.array([rng.uniform(10, K.width - 10), rng.uniform(10, K.height - 10)])
                Z = rng.uniform(0.3, 1.0)
                X_cam = np.array([(uv[0] - K.cx) / K.fx * Z, (uv[1] - K.cy) / K.fy * Z, Z])
                X_world = T[:3, :3] @ X_cam + T[:3, 3]
                radius = 5.0 * Z / K.fx
                shape = p.createVisualShape(p.GEOM_SPHERE, radius=radius, physicsClientId=r.client)
                body = p.createMultiBody(0, -1, shape, X_world.tolist(), physicsClientId=r.client)
                r._seg_lut[body] = 7
                out = r.render(T, K, depth=True, segmentation=True)
                rows_, cols_ = np.nonzero(out.seg == 7)
                if len(rows_):
                    errs.append([cols_.mean() + 0.5 - uv[0], rows_.mean() + 0.5 - uv[1]])
                    d = float(out.depth[int(uv[1]), int(uv[0])])
                    depth_ok.append(abs(d - (Z - radius * Z / np.linalg.norm(X_cam))) <= 0.3 * radius)
                else:
                    errs.append([float("nan")] * 2)
                    depth_ok.append(False)
                p.removeBody(body, physicsClientId=r.client)
                del r._seg_lut[body]
        e = np.asarray(errs, dtype=np.float64)
        visible = bool(np.isfinite(e).all())
        max_err = float(np.abs(e).max()) if visible else None
        rows.append({"camera": f"{K.width}x{K.height}", "fx_fy_cx_cy": [K.fx, K.fy, K.cx, K.cy],
                     "max_error_px": max_err, "mean_offset_px": np.nanmean(e, 0).round(4).tolist() if len(e) else None,
                     "all_visible": visible, "depth_ok": bool(all(depth_ok)),
                     "pass": bool(visible and max_err < MARKER_TOLERANCE_PX and all(depth_ok))})
    return {"engine": engine, "pixel_shift": list(PIXEL_SHIFT[engine]), "tolerance_px": MARKER_TOLERANCE_PX,
            "markers_per_camera": markers, "cameras": rows, "pass": all(r["pass"] for r in rows)}


def child_egl_probe(args: dict, result: dict, save) -> None:
    import importlib.util

    result["tiny_marker"] = marker_check("tiny")
    save()
    probe = result["probe"] = {"plugin_installed": False}
    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or spec.origin is None:
        save()
        return
    probe.update(plugin_installed=True, plugin_path=spec.origin, stage="loadPlugin")
    save()
    from cnsdata.sim._pybullet import import_pybullet

    p = import_pybullet()
    c = p.connect(p.DIRECT)
    t0 = now()
    pid = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=c)
    _flush_c_stdio()
    probe.update(plugin_id=int(pid), load_s=now() - t0, loaded=pid >= 0)
    if pid < 0:
        probe["stage"] = "done"
        save()
        return
    probe["stage"] = "render a box"
    save()
    box = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.1, 0.1, 0.1], rgbaColor=[0.8, 0.2, 0.2, 1],
                              physicsClientId=c)
    body = p.createMultiBody(0, -1, box, [0, 0, 0], physicsClientId=c)
    vm = p.computeViewMatrix([0.3, -0.6, 0.4], [0, 0, 0], [0, 0, 1])
    pm = p.computeProjectionMatrixFOV(60, 1.0, 0.01, 10.0)
    t0 = now()
    _, _, rgba, _, seg = p.getCameraImage(64, 64, vm, pm, renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=c)
    probe["first_render_s"] = now() - t0
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(64, 64, 4)[..., :3]
    seg = np.asarray(seg).reshape(64, 64)
    probe["render_ok"] = bool(rgb.std() > 1.0 and np.any(seg == body))
    p.unloadPlugin(pid, physicsClientId=c)
    p.disconnect(c)
    _flush_c_stdio()
    probe["stage"] = "done"
    save()
    result["egl_marker"] = marker_check("egl")
    _flush_c_stdio()
    save()


def child_egl_ground(args: dict, result: dict, save) -> None:
    """The project's EGL path as it is: Renderer(engine='egl'), load_scene, render."""
    from cnsdata.geometry import Intrinsics, look_at
    from cnsdata.sim.render import Renderer

    result["stage"] = "Renderer(engine='egl')"
    save()
    r = Renderer(64, 64, "egl")
    result["stage"] = "load_scene (a ground quad, an OBJ file)"
    save()
    spec = dataclasses.replace(_marker_spec(), ground=dataclasses.replace(_marker_spec().ground, size=2.0))
    r.load_scene(spec)
    result["stage"] = "render"
    save()
    out = r.render(look_at(np.array([0.3, -0.2, 0.5]), np.zeros(3)), Intrinsics.canonical(64), segmentation=True)
    r.close()
    _flush_c_stdio()
    result.update(stage="done", ok=True, ground_pixels=int(np.count_nonzero(out.seg == 0)))
    save()


def child_scenes(args: dict, result: dict, save) -> None:
    """Render the same scenes and poses with one engine; times and images (npz) per size."""
    from cnsdata.geometry import Intrinsics
    from cnsdata.sim.catalog import load_catalog
    from cnsdata.sim.render import Renderer
    from cnsdata.sim.sampling import PoseConfig, center_in_view, hemisphere_pose_pair
    from cnsdata.sim.scene import SceneConfig, assemble_scene

    engine, seed, n, fresh = args["engine"], args["seed"], args["scenes"], args.get("fresh", False)
    cfg, pcfg = SceneConfig(), PoseConfig()
    catalog = load_catalog(cfg.catalog)
    arrays, result["sizes"] = {}, {}
    for size in args["sizes"]:
        K = Intrinsics.canonical(size)
        t = {"frame": [], "rgb": [], "load": [], "renderer": []}
        rgbs, segs, r = [], [], None
        try:
            for i in range(n):
                if r is None or fresh:
                    if r is not None:
                        r.close()
                    s = now()
                    r = Renderer(size, size, engine)
                    t["renderer"].append(now() - s)
                spec = assemble_scene(np.random.default_rng([seed, i]), catalog, cfg, 1.0, "train", f"check-{i:03d}")
                s = now()
                r.load_scene(spec, {catalog.name: catalog})
                t["load"].append(now() - s)
                rng = np.random.default_rng([seed, i, 1])
                for _ in range(200):
                    T_des, T_cur = hemisphere_pose_pair(rng, pcfg, spec.center, spec.scene_scale)
                    if center_in_view(T_des, K, spec.center) and center_in_view(T_cur, K, spec.center):
                        break
                for T, which in ((T_des, "desired"), (T_cur, "current")):
                    light = spec.light_for(which)
                    s = now()
                    out = r.render(T, K, light, segmentation=True)
                    t["frame"].append(now() - s)
                    s = now()
                    r.render(T, K, light)
                    t["rgb"].append(now() - s)
                    rgbs.append(out.rgb)
                    segs.append(out.seg.astype(np.int16))
        finally:
            if r is not None:
                r.close()
        ms = {k: [1e3 * x for x in v] for k, v in t.items()}
        result["sizes"][str(size)] = {
            "frames": len(ms["frame"]), "scenes": n, "frame_ms": float(np.mean(ms["frame"])),
            "frame_ms_median": float(np.median(ms["frame"])), "rgb_ms": float(np.mean(ms["rgb"])),
            "load_scene_ms": float(np.mean(ms["load"])), "renderer_start_ms": float(np.mean(ms["renderer"])),
            "first_frame_ms": ms["frame"][0]}
        arrays[f"rgb_{size}"], arrays[f"seg_{size}"] = np.stack(rgbs), np.stack(segs)
        np.savez(args["npz"], **arrays)
        _flush_c_stdio()
        save()


def child_datagen(args: dict, result: dict, save) -> None:
    """Build shards with the project's ShardBuilder (what `cnsdata generate` runs in a worker)."""
    from cnsdata.dataset.generate import ShardBuilder
    from cnsdata.dataset.manifest import SHARD_DIR
    from cnsdata.dataset.recipe import load_data_recipe

    recipe = load_data_recipe(args["recipe"], args["overrides"])
    out = Path(args["out"])
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    t0 = now()
    builder = ShardBuilder(recipe, revision="gpu-check")
    result["builder_s"] = now() - t0
    result["shards"] = []
    t0 = now()
    for k in args["shards"]:
        _, stats = builder.build(k, out)
        result["shards"].append(dataclasses.asdict(stats))
        result["wall_s"] = now() - t0
        save()
    builder.close()
    _flush_c_stdio()


def child_ddp(args: dict, result: dict, save) -> None:
    import datetime as dt

    import torch
    import torch.distributed as tdist

    from cnstrain.losses import servo_loss
    from cnstrain.model import CNSNet, ModelConfig

    cuda = args["cuda"]
    if args.get("threads"):
        torch.set_num_threads(args["threads"])
    backend = "nccl" if cuda else "gloo"
    dev = torch.device("cuda", 0) if cuda else torch.device("cpu")
    result.update(backend=backend, stage="init_process_group")
    save()
    if cuda:
        torch.cuda.set_device(0)
    t0 = now()
    tdist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{args['port']}", rank=0, world_size=1,
                             timeout=dt.timedelta(seconds=60))
    result["init_s"] = now() - t0
    if cuda:
        v = torch.cuda.nccl.version()
        result["nccl_version"] = ".".join(map(str, v)) if isinstance(v, tuple) else str(v)
    result["stage"] = "all_reduce"
    save()
    x = torch.arange(1 << 20, dtype=torch.float32, device=dev)
    tdist.all_reduce(x)
    result["all_reduce_ok"] = bool(torch.equal(x, torch.arange(1 << 20, dtype=torch.float32, device=dev)))
    result["stage"] = "DistributedDataParallel step"
    save()
    torch.manual_seed(0)
    model = CNSNet(ModelConfig(image_size=64, width=64, depth=1, heads=2, matching_layers=("self", "cross"),
                               anchors=4, fine_width=16, controller_width=64, controller_depth=1)).to(dev)
    ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[0] if cuda else None)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    img = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8, device=dev)
    loss = servo_loss(ddp(img, img.flip(0)), torch.randn(4, 6, device=dev))[0]
    loss.backward()
    grads_ok = all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    opt.step()
    if cuda:
        torch.cuda.synchronize()
    tdist.destroy_process_group()
    result.update(stage="done", ddp_step_ok=bool(grads_ok and torch.isfinite(loss)), ok=True)
    save()


CHILDREN = {"egl_probe": child_egl_probe, "egl_ground": child_egl_ground, "scenes": child_scenes,
            "datagen": child_datagen, "ddp": child_ddp}


def child_main(name: str, args: dict, out: str) -> int:
    result: dict = {}

    def save():
        atomic_write_text(out, json.dumps(result))

    try:
        CHILDREN[name](args, result, save)
    except BaseException as e:  # noqa: BLE001 - recorded for the parent
        result["error"] = describe_exc(e)
        save()
        return 1
    save()
    return 0


# ------------------------------------------------------------------------------- the runner


class Section:
    """One section's record and time budget; parts it could not run are noted with a reason."""

    def __init__(self, runner, name: str, budget: float):
        self.runner, self.name, self.budget = runner, name, budget
        self.t0 = now()
        self.deadline = min(self.t0 + budget, runner.hard_deadline - runner.reserve)
        self.record = {"status": "running", "budget_s": budget, "seconds": None, "results": {}}
        self.results = self.record["results"]

    def left(self) -> float:
        return self.deadline - now()

    def skip(self, part: str, reason: str) -> None:
        self.record.setdefault("skipped_parts", []).append({"part": part, "reason": reason})
        self.runner.skipped.append((f"{self.name}: {part}", reason))

    def not_measured(self, part: str, reason: str = "section budget spent") -> None:
        self.record.setdefault("not_measured", []).append({"part": part, "reason": reason})


class Runner:
    def __init__(self, args):
        self.args = args
        self.start = now()
        self.hard_cap = float(args.hard_cap)
        self.hard_deadline = self.start + self.hard_cap
        self.reserve = min(8.0, 0.1 * self.hard_cap)  # sections end this long before the cap
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix="gpu-check-"))
        self.children = Children(self.tmp)
        self.lock = threading.RLock()
        self.skipped: list[tuple[str, str]] = []
        self.checks: dict = {}
        self.current: Section | None = None
        self.cuda, self.cuda_reason = cuda_status()
        threads = args.threads if args.threads is not None else (1 if args.quick else 0)
        if threads:
            import torch

            torch.set_num_threads(threads)
        self.plan = make_plan(args.quick, self.cuda)
        self.selected = [s.strip() for s in args.sections.split(",")] if args.sections else list(SECTIONS)
        self.egl: dict = {}
        self.report = {
            "script": "benchmarks/gpu_check.py", "format": 1, "argv": sys.argv[1:],
            "started": datetime.datetime.now().isoformat(timespec="seconds"), "plan": self.plan.name,
            "hard_cap_s": self.hard_cap, "cuda": {"available": self.cuda, "reason": self.cuda_reason},
            "sections": {}, "skipped": [], "checks": self.checks, "complete": False,
        }
        self.n_child = 0

    # -- children

    def child(self, sec: Section, name: str, args: dict, timeout: float | None = None) -> ChildResult:
        self.n_child += 1
        out = self.tmp / f"child-{self.n_child:03d}-{name}.json"
        timeout = sec.left() if timeout is None else min(timeout, sec.left())
        t0 = now()
        proc = self.children.start(child_cmd(name, args, out), env=self.child_env())
        stdout, stderr, timed_out = self.children.wait(proc, timeout)
        return ChildResult(proc.returncode, timed_out, now() - t0, stdout, stderr, read_child_out(out))

    def child_env(self) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        return env

    # -- writing

    def finish_report(self) -> None:
        self.report["skipped"] = [{"part": p, "reason": r} for p, r in self.skipped]
        self.report["total_seconds"] = round(now() - self.start, 2)

    def write(self) -> None:
        with self.lock:
            self.finish_report()
            data = json.dumps(self.report, indent=1, sort_keys=False, default=str)
            atomic_write_text(self.out / "gpu_check.json", data)
            try:
                md = render_markdown(self.report)
            except Exception as e:  # the JSON is what counts
                md = f"# Accelerator check\n\nmarkdown failed: {describe_exc(e)}\n"
            (self.out / "gpu_check.md").write_text(md)

    def abort(self, why: str) -> None:
        """The hard cap: end the children, write what there is, leave."""
        got = self.lock.acquire(timeout=5)
        try:
            self.children.kill_all()
            if self.current is not None and self.current.record["status"] == "running":
                self.current.record.update(status="timeout", error=why, seconds=round(now() - self.current.t0, 2))
            self.report["aborted"] = why
            for name in SECTIONS:
                self.report["sections"].setdefault(name, {"status": "skipped", "reason": f"not reached: {why}",
                                                          "seconds": 0.0, "results": {}})
            self.write()
            shutil.rmtree(self.tmp, ignore_errors=True)
            print(f"gpu_check: {why}; wrote {self.out}/gpu_check.json", flush=True)
        finally:
            if got:
                self.lock.release()
        os._exit(0)

    # -- the run

    def run(self) -> int:
        watchdog = threading.Timer(max(0.0, self.hard_deadline - now()), self.abort,
                                   args=(f"hard cap of {self.hard_cap:.0f} s reached",))
        watchdog.daemon = True
        watchdog.start()
        try:
            for name in SECTIONS:
                self.run_section(name)
            self.report["complete"] = True
        except KeyboardInterrupt:
            self.children.kill_all()
            self.report["aborted"] = "interrupted"
        finally:
            watchdog.cancel()
            self.write()
            shutil.rmtree(self.tmp, ignore_errors=True)
        self.print_summary()
        failed = [k for k, v in self.checks.items() if v is False]
        errors = [k for k, v in self.report["sections"].items() if v["status"] in ("error", "timeout")]
        return 1 if self.args.strict and (failed or errors) else 0

    def run_section(self, name: str) -> None:
        sec = Section(self, name, float(self.plan.budgets[name]))
        with self.lock:
            self.report["sections"][name] = sec.record
            self.current = sec
        if name not in self.selected:
            sec.record.update(status="skipped", reason="not selected (--sections)", seconds=0.0)
            return
        if sec.left() < min(3.0, self.reserve):
            sec.record.update(status="skipped", reason=f"the run's hard cap ({self.hard_cap:.0f} s) leaves no time",
                              seconds=0.0)
            self.skipped.append((name, "hard cap reached"))
            return
        print(f"gpu_check: {name} (budget {sec.budget:.0f} s) ...", flush=True)
        try:
            if name == self.args.stall_in:  # the test of the hard cap: a section that never returns
                time.sleep(10 * self.hard_cap)
            status = SECTION_FUNCS[name](self, sec) or "ok"
            sec.record["status"] = status
            if sec.record.get("not_measured") and status == "ok":
                sec.record["status"] = "partial"
        except Exception as e:  # noqa: BLE001 - a section's failure is a result
            sec.record.update(status="error", error=describe_exc(e))
        sec.record["seconds"] = round(now() - sec.t0, 2)
        print(f"gpu_check: {name}: {sec.record['status']} in {sec.record['seconds']:.1f} s"
              + (f" ({sec.record['error']})" if sec.record.get("error") else ""), flush=True)
        self.write()

    def print_summary(self) -> None:
        checks = ", ".join(f"{k} {'pass' if v else 'FAIL' if v is False else 'n/a'}" for k, v in self.checks.items())
        print(f"gpu_check: checks: {checks or 'none'}")
        if self.skipped:
            by_reason: dict[str, list[str]] = {}
            for part, reason in self.skipped:
                by_reason.setdefault(reason, []).append(part)
            groups = [f"{', '.join(parts)} ({reason})" for reason, parts in by_reason.items()]
            print("gpu_check: skipped: " + "; ".join(groups))
        else:
            print("gpu_check: nothing skipped")
        print(f"gpu_check: {self.report['total_seconds']:.1f} s; wrote {self.out / 'gpu_check.json'} and "
              f"{self.out / 'gpu_check.md'}")


# ------------------------------------------------------------------------------ sections


def section_env(run: Runner, sec: Section):
    import importlib.metadata as md

    import torch

    r = sec.results
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = None
    versions = {"python": platform.python_version(), "torch": torch.__version__, "torch_cuda": torch.version.cuda}
    for dist in ("numpy", "pybullet", "opencv-python-headless"):
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            versions[dist] = None
    r.update(cpu=cpu, cores=os.cpu_count(), memory_gib=round(mem, 1) if mem else None, platform=platform.platform(),
             versions=versions, torch_threads=torch.get_num_threads(), plan=run.plan.name)
    if not run.cuda:
        sec.skip("GPU properties", run.cuda_reason)
        return "ok"
    t0 = now()
    torch.zeros(1, device="cuda")
    torch.cuda.synchronize()
    r["cuda_init_s"] = now() - t0
    props = torch.cuda.get_device_properties(0)
    r["gpu"] = {"name": props.name, "memory_gib": round(props.total_memory / 2**30, 1),
                "capability": f"{props.major}.{props.minor}", "count": torch.cuda.device_count(),
                "cudnn": torch.backends.cudnn.version(), "bf16_supported": torch.cuda.is_bf16_supported(),
                "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
                "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32}
    if shutil.which("nvidia-smi"):
        res = run_cmd(run.children, ["nvidia-smi", "--query-gpu=name,driver_version,memory.total,power.limit",
                                     "--format=csv,noheader"], timeout=min(15, sec.left()))
        r["nvidia_smi"] = res.stdout.strip() if res.ok else res.problem()
    return "ok"


def _gl_strings(text: str) -> dict:
    out = {}
    for key in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION"):
        m = re.search(rf"^{key}=(.*)$", text, re.M)
        if m:
            out[key.lower()] = m.group(1).strip()
    m = re.search(r"EGL device choice:.*", text)
    if m:
        out["egl_device_choice"] = m.group(0).strip()
    return out


def section_egl(run: Runner, sec: Section):
    r = sec.results
    res = run.child(sec, "egl_probe", {}, timeout=sec.left() * 0.7)
    out = res.result
    r["tiny_marker"] = out.get("tiny_marker")
    probe = out.get("probe", {})
    gl = _gl_strings((res.stdout or "") + "\n" + (res.stderr or ""))
    r["probe"] = {**probe, **gl, "child_seconds": round(res.seconds, 2)}
    if res.problem():
        r["probe"]["problem"] = res.problem()
    run.checks["tiny_marker_pinhole"] = (out["tiny_marker"]["pass"] if out.get("tiny_marker") else None)
    loaded = bool(probe.get("loaded")) and bool(probe.get("render_ok"))
    software = bool(SOFTWARE_GL.search(gl.get("gl_renderer", ""))) if loaded else None
    r["egl_usable"], r["software"] = loaded, software
    run.egl = {"usable": loaded, "software": software, "renderer": gl.get("gl_renderer"), "load_scene_ok": None}
    if not loaded:
        if not probe.get("plugin_installed"):
            why = "pybullet's eglRenderer plugin is not installed"
        elif probe.get("loaded") is False:
            why = "the EGL plugin did not load (no EGL driver?)"
        else:
            why = f"the EGL plugin failed: {res.problem() or 'it rendered nothing'} at stage {probe.get('stage')!r}"
        r["reason"] = why
        sec.skip("EGL marker check, EGL timings", why)
        run.checks["egl_marker_pinhole"] = None
        return "skipped"
    if software:
        sec.skip("hardware EGL", f"EGL runs on a software rasteriser ({gl.get('gl_renderer')}): its figures are "
                                 "CPU figures")
    r["egl_marker"] = out.get("egl_marker")
    run.checks["egl_marker_pinhole"] = out["egl_marker"]["pass"] if out.get("egl_marker") else False
    if not out.get("egl_marker"):
        r["egl_marker_problem"] = res.problem() or "no result"
    # The project's own EGL path, as the generator uses it.
    g = run.child(sec, "egl_ground", {}, timeout=max(5.0, sec.left()))
    ok = bool(g.ok and g.result.get("ok"))
    r["load_scene"] = {"ok": ok, "stage": g.result.get("stage"), "problem": g.problem(),
                       "seconds": round(g.seconds, 2)}
    run.egl["load_scene_ok"] = ok
    run.checks["egl_renderer_load_scene"] = ok
    return "ok"


def _image_diff(a_npz: Path, b_npz: Path, size: int, n_scenes: int) -> dict | None:
    try:
        a, b = np.load(a_npz), np.load(b_npz)
        ra, rb = a[f"rgb_{size}"].astype(np.int16), b[f"rgb_{size}"].astype(np.int16)
        sa, sb = a[f"seg_{size}"], b[f"seg_{size}"]
    except (OSError, KeyError, ValueError):
        return None
    n = min(len(ra), len(rb))
    mad = np.abs(ra[:n] - rb[:n]).reshape(n, -1).mean(1)
    agree = (sa[:n] == sb[:n]).reshape(n, -1).mean(1)
    per_scene = mad.reshape(-1, 2).mean(1) if n % 2 == 0 else mad
    later = float(per_scene[1:].mean()) if len(per_scene) > 1 else None
    return {"frames": int(n), "mad": float(mad.mean()), "mad_median": float(np.median(mad)),
            "mad_max": float(mad.max()), "mad_first_scene": float(per_scene[0]), "mad_later_scenes": later,
            "mad_by_scene": per_scene.round(2).tolist(), "seg_agreement": float(agree.mean())}


def section_render(run: Runner, sec: Section):
    plan, r = run.plan, sec.results
    sizes, n, seed = list(plan.render_sizes), plan.render_scenes, 17
    egl_ok = run.egl.get("usable")
    if "egl" not in run.selected:  # not probed: probe the plugin cheaply through the scene run itself
        egl_ok = True
    r.update(sizes=sizes, scenes=n, frames_per_scene=2, seed=seed,
             timing="Renderer.render per frame, rgb + segmentation (as the generator's visibility check) "
                    "and rgb only; assembly is not timed")
    npz = {k: run.tmp / f"render-{k}.npz" for k in ("tiny", "egl", "fresh")}
    engines = [("tiny", {"engine": "tiny", "sizes": sizes}), ]
    if egl_ok:
        engines.append(("egl", {"engine": "egl", "sizes": sizes}))
    else:
        sec.skip("EGL ms per frame, image differences", "EGL unusable (see the egl section)")
    out = {}
    for key, a in engines:
        if sec.left() < 3:
            sec.not_measured(f"{key} timings")
            continue
        res = run.child(sec, "scenes", {**a, "scenes": n, "seed": seed, "npz": str(npz[key]), "tmp": str(run.tmp)},
                        timeout=sec.left() * (0.45 if key == "tiny" else 0.8))
        out[key] = res.result.get("sizes", {})
        r.setdefault("child_s", {})[key] = round(res.seconds, 2)
        if res.problem():
            r[f"{key}_problem"] = res.problem()
    rows = []
    for size in sizes:
        t, e = out.get("tiny", {}).get(str(size)), out.get("egl", {}).get(str(size))
        row = {"px": size, "tiny": t, "egl": e}
        if t and e:
            row["speedup_frame"] = t["frame_ms"] / e["frame_ms"]
            row["speedup_rgb"] = t["rgb_ms"] / e["rgb_ms"]
            row["diff"] = _image_diff(npz["tiny"], npz["egl"], size, n)
        rows.append(row)
    r["rows"] = rows
    if egl_ok and out.get("egl") and sec.left() > 5:
        fs = plan.fresh_size if plan.fresh_size in sizes else sizes[0]
        res = run.child(sec, "scenes", {"engine": "egl", "sizes": [fs], "fresh": True, "scenes": n,
                                        "seed": seed, "npz": str(npz["fresh"]), "tmp": str(run.tmp)},
                        timeout=sec.left() * 0.6)
        r.setdefault("child_s", {})["egl_fresh"] = round(res.seconds, 2)
        reuse = _image_diff(npz["fresh"], npz["egl"], fs, n)  # the reused renderer against fresh ones
        r["fresh_renderer"] = {"px": fs, "egl": res.result.get("sizes", {}).get(str(fs)),
                               "diff": _image_diff(npz["tiny"], npz["fresh"], fs, n), "reused_vs_fresh": reuse,
                               "problem": res.problem()}
        run.checks["egl_reused_renderer_matches_fresh"] = bool(reuse and reuse["mad_max"] < 1.0)
    elif egl_ok:
        sec.not_measured("EGL with a fresh renderer per scene")
    return "ok"


# -- training


def net_recipe(net: str, size: int, amp: str, device: str, batch: int | None = None):
    from cnstrain.recipe import load_train_recipe

    sets = [f"model.image_size={size}", f"train.amp='{amp}'", f"train.device='{device}'"]
    if batch:
        sets.append(f"train.batch_size={batch}")
    return load_train_recipe(ROOT / NETWORKS[net][0], sets)


def build_model(net: str, recipe):
    import torch

    from cnstrain.model import CNSNet

    torch.manual_seed(0)
    if NETWORKS[net][1]:
        # The paper's frozen ViT-B/16 backbone, built with random weights (nothing is loaded:
        # timing and memory do not depend on the weights).
        cfg = dataclasses.replace(recipe.model, pretrained_backbone="(random ViT-B/16, not loaded)")
        return CNSNet(cfg, load_pretrained=False)
    return CNSNet(recipe.model)


def _sync(dev) -> None:
    import torch

    if dev.type == "cuda":
        torch.cuda.synchronize()


def _free(dev) -> None:
    import torch

    gc.collect()
    if dev.type == "cuda":
        torch.cuda.empty_cache()


def _is_oom(e: BaseException) -> bool:
    import torch

    return isinstance(e, torch.cuda.OutOfMemoryError) or "out of memory" in str(e).lower()


class Trainer:
    """One network on one device: an optimiser step as cnstrain.train runs it, minus the loader
    (random images and labels of the batch's shape on the device)."""

    def __init__(self, net: str, size: int, device: str):
        import torch

        from cnstrain.train import param_groups

        self.net, self.size, self.dev = net, size, torch.device(device)
        self.recipe = net_recipe(net, size, "off", self.dev.type)
        t0 = now()
        self.model = build_model(net, self.recipe).to(self.dev).train()
        self.build_s = now() - t0
        o = self.recipe.optim
        self.opt = torch.optim.AdamW(param_groups(self.model, o.weight_decay), lr=o.lr, betas=(o.beta1, o.beta2),
                                     eps=o.eps)
        self.params = self.model.trainable_parameters()
        self.n_params = sum(p.numel() for p in self.model.parameters())
        self.n_trainable = sum(p.numel() for p in self.params)

    def step_fn(self, amp: str, batch: int):
        import torch

        from cnstrain.train import autocast_for, recipe_loss

        recipe = net_recipe(self.net, self.size, amp, self.dev.type, batch)
        gen = torch.Generator().manual_seed(batch)
        s = self.size
        cur = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, generator=gen).to(self.dev)
        des = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, generator=gen).to(self.dev)
        labels = {"label": (0.3 * torch.randn(batch, 6, generator=gen)).to(self.dev)}
        scaler = torch.amp.GradScaler(self.dev.type, enabled=amp == "fp16")
        clip = recipe.optim.grad_clip
        model, opt, params = self.model, self.opt, self.params

        def step():
            opt.zero_grad(set_to_none=True)
            with autocast_for(recipe, self.dev):
                out = model(cur, des)
            loss = recipe_loss(out, labels, recipe)[0]
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            if clip > 0:
                torch.nn.utils.clip_grad_norm_(params, clip)
            scaler.step(opt)
            scaler.update()
            return loss.detach()

        return step, scaler

    def measure(self, amp: str, batch: int, min_s: float, max_steps: int, deadline: float) -> dict:
        import torch

        cuda = self.dev.type == "cuda"
        _free(self.dev)
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        step, scaler = self.step_fn(amp, batch)
        t0 = now()
        loss = step()
        _sync(self.dev)
        first_s = now() - t0
        times, losses = [], [float(loss)]
        while len(times) < max_steps:  # at least one timed step, then until min_s or the deadline
            t0 = now()
            loss = step()
            _sync(self.dev)
            times.append(now() - t0)
            losses.append(float(loss))
            if now() > deadline or (sum(times) >= min_s and len(times) >= 2):
                break
        row = {"net": self.net, "px": self.size, "amp": amp, "batch": batch, "first_step_s": first_s,
               "steps_timed": len(times), "finite_loss": bool(np.isfinite(losses).all())}
        if times:
            row["step_ms"] = 1e3 * statistics.median(times)
            row["samples_per_s"] = batch * len(times) / sum(times)
        if cuda:
            row["peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
        if amp == "fp16":
            row["grad_scale"] = float(scaler.get_scale())
        return row

    def fits(self, amp: str, batch: int) -> tuple[bool, dict]:
        """One warm-up and one timed step at ``batch``; (False, ...) when it runs out of memory."""
        import torch

        cuda = self.dev.type == "cuda"
        _free(self.dev)
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        info, oom = {"batch": batch}, None
        try:
            step, _ = self.step_fn(amp, batch)
            step()
            _sync(self.dev)
            t0 = now()
            step()
            _sync(self.dev)
            info["step_s"] = now() - t0
            if cuda:
                info["peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
        except Exception as e:  # noqa: BLE001
            if not _is_oom(e):
                raise
            oom = describe_exc(e)[:200]
        self.opt.zero_grad(set_to_none=True)
        _free(self.dev)
        if oom:
            info["oom"] = oom
            return False, info
        return True, info

    def close(self) -> None:
        dev = self.dev
        del self.model, self.opt, self.params
        _free(dev)


def largest_batch(tr: Trainer, amp: str, start: int, cap: int, deadline: float) -> dict:
    """Double from ``start`` until a step runs out of memory (or ``cap``), then bisect between the
    last batch that fitted and the first that did not, while the budget allows."""
    fit_b, fit_info, oom_b, probes, why_stop = None, None, None, [], None
    b, last_s = start, None
    while b <= cap:
        est = (last_s or 0.0) * 2 * 2.5
        if now() + est > deadline:
            why_stop = "section budget"
            break
        ok, info = tr.fits(amp, b)
        probes.append(info)
        if not ok:
            oom_b = b
            break
        fit_b, fit_info, last_s = b, info, info.get("step_s")
        b *= 2
    else:
        why_stop = f"cap {cap}"
    while fit_b and oom_b and oom_b - fit_b > max(1, fit_b // 8):
        mid = (fit_b + oom_b) // 2
        if now() + (last_s or 0.0) * 2.5 * mid / fit_b > deadline:
            why_stop = "section budget (bisection)"
            break
        ok, info = tr.fits(amp, mid)
        probes.append(info)
        if ok:
            fit_b, fit_info = mid, info
        else:
            oom_b = mid
    res = {"net": tr.net, "px": tr.size, "amp": amp, "largest_fitting": fit_b, "first_oom": oom_b,
           "stopped_by": why_stop if oom_b is None else "out of memory", "probes": probes}
    if fit_info:
        res["peak_mib_at_largest"] = fit_info.get("peak_mib")
        if fit_info.get("step_s"):
            res["samples_per_s_at_largest"] = fit_b / fit_info["step_s"]
    return res


def section_train(run: Runner, sec: Section):
    plan, r = run.plan, sec.results
    device = "cuda" if run.cuda else "cpu"
    amps = ["off", "bf16"] + (["fp16"] if run.cuda else [])
    if not run.cuda:
        sec.skip("fp16 with the grad scaler, peak GPU memory, largest batch on a GPU", run.cuda_reason)
    import torch

    r.update(device=device, amps=amps, torch_threads=torch.get_num_threads(),
             step="forward, recipe_loss, backward, unscale, clip, AdamW (param_groups of cnstrain.train); "
                  "random uint8 images on the device, no loader")
    rows, searches, nets = [], [], {}
    n_cfg = len(plan.train_configs)
    for i, (net, size) in enumerate(plan.train_configs):
        # Share the remaining budget between the configurations still to run.
        cfg_deadline = now() + sec.left() / (n_cfg - i)
        if sec.left() < 2:
            sec.not_measured(f"{net} at {size} px")
            continue
        tr = Trainer(net, size, device)
        nets[net] = {"parameters": tr.n_params, "trainable": tr.n_trainable}
        batch = plan.train_batch.get(net) or tr.recipe.train.batch_size
        search = (net, size) in plan.search_configs
        for j, amp in enumerate(amps):
            left = cfg_deadline - now()
            share = left * (0.5 if search else 1.0) / (len(amps) - j)
            if left < 1:
                sec.not_measured(f"{net} at {size} px, {amp}")
                continue
            try:
                row = tr.measure(amp, batch, min(plan.train_min_s, share * 0.6), plan.train_max_steps, now() + share)
            except Exception as e:  # noqa: BLE001
                row = {"net": net, "px": size, "amp": amp, "batch": batch, "error": describe_exc(e)}
            rows.append(row)
            r["rows"] = rows
        if search:
            s_amp = "fp16" if run.cuda else "bf16"
            cap = batch * plan.search_cap_factor if plan.search_cap_factor else plan.search_cap
            try:
                searches.append(largest_batch(tr, s_amp, batch, cap, cfg_deadline))
            except Exception as e:  # noqa: BLE001
                searches.append({"net": net, "px": size, "amp": s_amp, "error": describe_exc(e)})
            r["largest_batch"] = searches
        tr.close()
        run.write()
    r.update(rows=rows, largest_batch=searches, networks=nets)
    if not run.cuda:
        r["largest_batch_note"] = (f"CPU: the search stops at {plan.search_cap_factor}x the start batch (no device "
                                   "memory to fill); the search proper runs on CUDA")
    return "ok"


# -- inference


def make_policy(model, device, precision: str):
    import torch

    from cnstrain.policy import NeuralPolicy

    class Policy(NeuralPolicy):
        """NeuralPolicy, with fp16 autocast as a third choice (it offers fp32 and bf16)."""

        def _autocast(self):
            if precision == "fp16":
                return torch.autocast(device_type=self.device.type, dtype=torch.float16)
            return super()._autocast()

    return Policy(model, device=device, amp=precision == "bf16")


def section_inference(run: Runner, sec: Section):
    import torch

    from cnsdata.control.policy import Observation
    from cnsdata.geometry import Intrinsics

    plan, r = run.plan, sec.results
    dev = torch.device("cuda" if run.cuda else "cpu")
    precisions = ["fp32", "bf16"] + (["fp16"] if run.cuda else [])
    if not run.cuda:
        sec.skip("fp16 inference, GPU frames per second", run.cuda_reason)
    r.update(device=dev.type, precisions=precisions, thresholds_fps=REALTIME_FPS, torch_threads=torch.get_num_threads(),
             what="act: NeuralPolicy.act on images at the network's size (no resize): forward, denormalisation, "
                  "gravity centres, hybrid law; forward: CNSNet under inference_mode; batch 1")
    rows = []
    n_cfg = len(plan.infer_configs)
    for i, (net, size) in enumerate(plan.infer_configs):
        cfg_deadline = now() + sec.left() / (n_cfg - i)
        if sec.left() < 1.5:
            sec.not_measured(f"{net} at {size} px")
            continue
        recipe = net_recipe(net, size, "off", dev.type)
        model = build_model(net, recipe).to(dev).eval()
        rng = np.random.default_rng(size)
        obs = Observation(rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                          rng.integers(0, 256, (size, size, 3), dtype=np.uint8), Intrinsics.canonical(size), 1.0)
        for j, prec in enumerate(precisions):
            share = (cfg_deadline - now()) / (len(precisions) - j)
            if share < 0.3:
                sec.not_measured(f"{net} at {size} px, {prec}")
                continue
            policy = make_policy(model, dev, prec)
            cur, des = policy._tensor(obs.current_rgb), policy._tensor(obs.desired_rgb)

            def forward():
                with torch.inference_mode(), policy._autocast():
                    model(cur, des)
                _sync(dev)

            def act():
                policy.act(obs)

            try:
                for _ in range(2):
                    forward()
                    act()
                times = {"forward": [], "act": []}
                end = now() + min(share * 0.8, 2 * plan.infer_min_s)
                while (now() < end or len(times["act"]) < 3) and len(times["act"]) < 500:
                    for k, fn in (("forward", forward), ("act", act)):
                        t0 = now()
                        fn()
                        times[k].append(now() - t0)
                    if now() > cfg_deadline + 2 * share:
                        break
                f_ms, a_ms = 1e3 * statistics.median(times["forward"]), 1e3 * statistics.median(times["act"])
                row = {"net": net, "px": size, "precision": prec, "calls": len(times["act"]), "forward_ms": f_ms,
                       "forward_fps": 1e3 / f_ms, "act_ms": a_ms, "act_fps": 1e3 / a_ms,
                       "act_outside_network_ms": a_ms - f_ms, "hybrid_last": bool(policy.last.hybrid),
                       "finite": bool(np.isfinite(policy.last.velocity).all())}
                row["real_time"] = {k: row["act_fps"] >= v for k, v in REALTIME_FPS.items()}
            except Exception as e:  # noqa: BLE001
                row = {"net": net, "px": size, "precision": prec, "error": describe_exc(e)}
            rows.append(row)
            r["rows"] = rows
        del model
        _free(dev)
    r["rows"] = rows
    return "ok"


# -- fit + resume


def _fit_cmd(recipe: Path, run_dir: Path, sets: list[str]) -> list[str]:
    cmd = [sys.executable, "-m", "cnstrain", "fit", str(recipe), "--run-dir", str(run_dir), "--no-progress"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def _final_state(run_dir: Path) -> dict:
    import torch
    from safetensors.torch import load_file

    from cnstrain.checkpoint import latest_checkpoint

    ck = latest_checkpoint(run_dir)
    state = {"step": int(ck.name.split("-")[1]), "weights": load_file(str(ck / "model.safetensors")),
             "optimizer": torch.load(ck / "optimizer.pt", weights_only=True, map_location="cpu")}
    if (ck / "scaler.pt").exists():
        state["scaler"] = torch.load(ck / "scaler.pt", weights_only=True, map_location="cpu")
    return state


def _compare_runs(a: Path, b: Path) -> dict:
    import torch

    from cnstrain.train import read_metrics

    def losses(d):
        return [(m["step"], m["loss"], m["loss_norm"], m["loss_dir"]) for m in read_metrics(d) if "loss" in m]

    sa, sb = _final_state(a), _final_state(b)
    w_equal = sa["weights"].keys() == sb["weights"].keys() and all(torch.equal(sa["weights"][k], sb["weights"][k])
                                                                   for k in sa["weights"])
    w_diff = max((float((sa["weights"][k].double() - sb["weights"][k].double()).abs().max()) for k in sa["weights"]
                  if k in sb["weights"]), default=0.0)
    oa, ob = sa["optimizer"]["state"], sb["optimizer"]["state"]
    o_equal = oa.keys() == ob.keys()
    for key in oa.keys() & ob.keys():
        x, y = oa[key], ob[key]
        o_equal &= x.keys() == y.keys() and all(torch.equal(torch.as_tensor(x[k]), torch.as_tensor(y[k])) for k in y)
    s_equal = sa.get("scaler") == sb.get("scaler")
    la, lb = losses(a), losses(b)
    return {"losses_equal": la == lb, "weights_equal": bool(w_equal), "optimizer_equal": bool(o_equal),
            "scaler_equal": bool(s_equal), "max_abs_weight_diff": w_diff, "steps": [sa["step"], sb["step"]],
            "bit_exact": bool(la == lb and w_equal and o_equal and s_equal and sa["step"] == sb["step"])}


def section_fit(run: Runner, sec: Section):
    from cnsdata.dataset.generate import generate
    from cnsdata.dataset.recipe import load_data_recipe
    from cnstrain.checkpoint import complete_checkpoints, step_of
    from cnstrain.train import read_metrics

    plan, r = run.plan, sec.results
    amp, device = ("fp16", "cuda") if run.cuda else ("off", "cpu")
    if not run.cuda:
        sec.skip("fp16 + grad scaler fit and resume", run.cuda_reason + " (ran fp32 on the CPU)")
    half = plan.fit_half
    data_over = ({"output": {"num_shards": 2, "samples_per_shard": 8, "samples_per_scene": 4},
                  "camera": {"width": 32, "height": 32}} if plan.fit_quick else {})
    data = run.tmp / "fit-data"
    t0 = now()
    with contextlib.redirect_stdout(io.StringIO()):
        generate(load_data_recipe(ROOT / "recipes/data/tiny.toml", data_over), data, workers=1, progress=False)
    r["dataset_s"] = now() - t0
    recipe = ROOT / "recipes/train/tiny-P.toml"
    sets = (QUICK_FIT_NET if plan.fit_quick else []) + [
        f'data.sources=[{{path="{data}"}}]', f"train.steps={2 * half}", "train.checkpoint_every=1",
        f"train.keep_last={2 * half + 2}", "train.log_every=1", "train.val_every=0", "train.threads=1",
        f"train.amp='{amp}'", f"train.device='{device}'", "schedule.warmup_steps=2"]
    r.update(recipe="recipes/train/tiny-P.toml", overrides=sets, amp=amp, device=device, steps=2 * half,
             resumed_at=half,
             method="A: 2N steps in one process; B: a copy of A's run directory cut back to checkpoint N (later "
                    "checkpoints removed), resumed by the same command in a fresh process; A and B compared")
    a, b = run.tmp / "fit-A", run.tmp / "fit-B"
    env = run.child_env()
    res = run_cmd(run.children, _fit_cmd(recipe, a, sets), timeout=sec.left() * 0.5, env=env)
    r["run_a_s"] = round(res.seconds, 2)
    if res.problem():
        r["run_a_problem"] = res.problem()
        run.checks["fit_resume_bit_exact"] = False
        return "error"
    shutil.copytree(a, b)
    for ck in complete_checkpoints(b):
        if step_of(ck) > half:
            shutil.rmtree(ck)
    res = run_cmd(run.children, _fit_cmd(recipe, b, sets), timeout=sec.left() * 0.9, env=env)
    r["run_b_s"] = round(res.seconds, 2)
    r["resume_message"] = next((ln for ln in res.stdout.splitlines() if "resuming" in ln), None)
    if res.problem():
        r["run_b_problem"] = res.problem()
        run.checks["fit_resume_bit_exact"] = False
        return "error"
    cmp = _compare_runs(a, b)
    r["comparison"] = cmp
    rows = [m for m in read_metrics(a) if "loss" in m]
    r["losses"] = [round(m["loss"], 6) for m in rows]
    r["finite_losses"] = bool(np.isfinite(r["losses"]).all())
    r["samples_per_s_last"] = rows[-1].get("samples_per_s") if rows else None
    if amp == "fp16":
        r["grad_scale"] = [m.get("grad_scale") for m in rows]
    run.checks["fit_resume_bit_exact"] = bool(cmp["bit_exact"] and r["resume_message"])
    if not cmp["bit_exact"] and sec.left() > 2 * r["run_a_s"]:
        # Tell a resume defect from a nondeterministic GPU: a second uninterrupted run.
        a2 = run.tmp / "fit-A2"
        res = run_cmd(run.children, _fit_cmd(recipe, a2, sets), timeout=sec.left() * 0.9, env=env)
        r["uninterrupted_runs_agree"] = _compare_runs(a, a2)["bit_exact"] if res.ok else res.problem()
    return "ok"


def section_ddp(run: Runner, sec: Section):
    r = sec.results
    if not run.cuda:
        sec.skip("nccl", run.cuda_reason + " (ran gloo on the CPU)")
    import torch

    res = run.child(sec, "ddp", {"cuda": run.cuda, "port": free_port(), "threads": torch.get_num_threads()})
    r.update(res.result)
    r["child_s"] = round(res.seconds, 2)
    if res.problem():
        r["problem"] = res.problem()
    run.checks["ddp_" + ("nccl" if run.cuda else "gloo")] = bool(res.ok and res.result.get("ok"))
    return "ok" if res.ok else "error"


def section_datagen(run: Runner, sec: Section):
    from cnsdata.dataset.recipe import load_data_recipe

    plan, r = run.plan, sec.results
    workers = plan.datagen_workers or os.cpu_count() or 1
    per_worker, sps = plan.datagen_shards_per_worker, plan.datagen_samples_per_shard
    recipe_path = ROOT / "recipes/experiments/data/paper.toml"
    paper = load_data_recipe(recipe_path)
    paper_pairs = paper.output.num_shards * paper.output.samples_per_shard
    s = plan.datagen_size
    r.update(recipe="recipes/experiments/data/paper.toml", px=s, workers=workers, samples_per_shard=sps,
             shards_per_worker=per_worker, paper_pairs=paper_pairs,
             what="one process per core, each a ShardBuilder (scene assembly, rendering, labels, jpeg, MCAP), "
                  "as `cnsdata generate --workers N` runs them; start-up excluded from the steady rate")
    engines = ["tiny"]
    if run.egl.get("usable") or "egl" not in run.selected:
        engines.append("egl")
    else:
        sec.skip("EGL data generation", "EGL unusable (see the egl section)")
    rows = []
    for e_i, engine in enumerate(engines):
        share = sec.left() / (len(engines) - e_i)
        if share < 3:
            sec.not_measured(f"{engine} generation")
            continue
        over = {"renderer": engine, "camera": {"width": s, "height": s},
                "output": {"samples_per_shard": sps, "samples_per_scene": min(sps, paper.output.samples_per_scene),
                           "num_shards": workers * per_worker}}
        out_dir = run.tmp / f"datagen-{engine}"
        t0 = now()
        procs = []
        for w in range(workers):
            path = run.tmp / f"datagen-{engine}-{w}.json"
            a = {"recipe": str(recipe_path), "overrides": over, "out": str(out_dir), "tmp": str(run.tmp),
                 "shards": list(range(w, workers * per_worker, workers))}
            procs.append((run.children.start(child_cmd("datagen", a, path), env=run.child_env()), path))
        problems, results = [], []
        for proc, path in procs:
            _, err, timed_out = run.children.wait(proc, share - (now() - t0))
            res = read_child_out(path)
            results.append(res)
            if timed_out or proc.returncode != 0:
                problems.append(("timed out" if timed_out else rc_text(proc.returncode))
                                + (f": {res.get('error')}" if res.get("error") else f"; {tail(err, 200)!r}"))
        wall = now() - t0
        shards = [st for res in results for st in res.get("shards", [])]
        samples = sum(st["samples"] for st in shards)
        row = {"renderer": engine, "px": s, "workers": workers, "samples": samples,
               "wall_s": wall, "problems": problems[:3], "failed_workers": len(problems)}
        rates = [sum(st["samples"] for st in res["shards"]) / res["wall_s"] for res in results
                 if res.get("shards") and res.get("wall_s")]
        if samples:
            wsum = sum(st["wall_s"] for st in shards)
            row.update(pairs_per_s_steady=sum(rates), pairs_per_s_wall=samples / wall,
                       render_share=sum(st["render_s"] for st in shards) / wsum,
                       ms_per_pair_per_worker=1e3 * wsum / samples,
                       paper_dataset_hours=paper_pairs / sum(rates) / 3600)
            if engine == "egl" and run.egl.get("software"):
                row["note"] = f"software EGL ({run.egl.get('renderer')})"
        rows.append(row)
        r["rows"] = rows
        shutil.rmtree(out_dir, ignore_errors=True)
    r["rows"] = rows
    return "ok"


def section_estimate(run: Runner, sec: Section):
    from cnstrain.recipe import load_train_recipe

    r, secs = sec.results, run.report["sections"]
    train_rows = secs.get("train", {}).get("results", {}).get("rows", [])
    items = []
    for name, net in (("paper-P", "paper-P"), ("paper-P", "paper-P+ViT-B/16"), ("cpu-P", "cpu-P")):
        rec = load_train_recipe(ROOT / f"recipes/train/{name}.toml")
        t, size = rec.train, rec.model.image_size
        amp = t.amp
        row = next((x for x in train_rows if x.get("net") == net and x.get("px") == size and x.get("amp") == amp
                    and x.get("samples_per_s")), None)
        item = {"recipe": f"recipes/train/{name}.toml", "network": net, "px": size, "amp": amp, "steps": t.steps,
                "batch": t.batch_size * t.grad_accum}
        if row is None:
            item["reason"] = f"{net} at {size} px with {amp} was not measured on this machine"
        else:
            per_sample = 1.0 / row["samples_per_s"]
            scale = row["batch"] / item["batch"]  # measured at another batch: per-sample cost carried over
            item.update(measured_batch=row["batch"], samples_per_s=row["samples_per_s"],
                        hours=t.steps * item["batch"] * per_sample / 3600,
                        note="optimiser steps only (no loader, validation, checkpoints)"
                        + ("" if scale == 1 else f"; measured at batch {row['batch']}"))
        items.append(item)
    r["training"] = items
    gen = secs.get("datagen", {}).get("results", {})
    r["generation"] = [{"renderer": x["renderer"], "px": x["px"], "workers": x["workers"],
                        "pairs_per_s": x.get("pairs_per_s_steady"), "paper_pairs": gen.get("paper_pairs"),
                        "paper_dataset_hours": x.get("paper_dataset_hours"), "note": x.get("note")}
                       for x in gen.get("rows", []) if x.get("pairs_per_s_steady")]
    inf = secs.get("inference", {}).get("results", {}).get("rows", [])
    r["real_time"] = [{"net": x["net"], "px": x["px"], "precision": x["precision"], "act_fps": x["act_fps"],
                       **x["real_time"]} for x in inf if "act_fps" in x]
    return "ok"


SECTION_FUNCS = {"env": section_env, "egl": section_egl, "render": section_render, "train": section_train,
                 "inference": section_inference, "fit": section_fit, "ddp": section_ddp, "datagen": section_datagen,
                 "estimate": section_estimate}


# ------------------------------------------------------------------------------ markdown


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _table(head: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def render_markdown(rep: dict) -> str:
    S = rep["sections"]
    env = S.get("env", {}).get("results", {})
    gpu, versions = env.get("gpu", {}), env.get("versions", {})
    out = ["# Accelerator check (benchmarks/gpu_check.py)\n",
           f"{rep['started']}, plan `{rep['plan']}`, {rep.get('total_seconds', 0):.0f} s"
           + (f", **aborted: {rep['aborted']}**" if rep.get("aborted") else "") + ".\n",
           f"Machine: {env.get('cpu', '?')}, {env.get('cores', '?')} cores, {env.get('memory_gib', '?')} GiB; "
           + (f"GPU {gpu.get('name')} ({gpu.get('memory_gib')} GiB)" if gpu else
              f"no GPU ({rep['cuda'].get('reason')})")
           + f"; torch {versions.get('torch', '?')}, pybullet {versions.get('pybullet', '?')}.\n"]
    out.append("## Sections\n")
    out.append(_table(["section", "status", "seconds", "budget s", "note"],
                      [[k, v["status"], v.get("seconds"), v.get("budget_s"),
                        (v.get("error") or v.get("reason") or "; ".join(
                            f"{p['part']}: {p['reason']}" for p in v.get("skipped_parts", [])))[:160]]
                       for k, v in S.items()]))
    out.append("Checks: " + ", ".join(f"{k} **{'pass' if v else 'FAIL' if v is False else 'n/a'}**"
                                      for k, v in rep["checks"].items()) + "\n")
    egl = S.get("egl", {}).get("results", {})
    if egl:
        pr = egl.get("probe", {})
        out.append("## EGL\n")
        out.append(f"Plugin installed: {fmt(pr.get('plugin_installed'))}; usable: {fmt(egl.get('egl_usable'))}; "
                   f"GL renderer: {pr.get('gl_renderer', '-')} "
                   f"({pr.get('gl_vendor', '-')}, {pr.get('gl_version', '-')}); "
                   f"software rasteriser: {fmt(egl.get('software'))}."
                   + (f" Problem: {pr['problem']}." if pr.get("problem") else "") + "\n")
        ls = egl.get("load_scene")
        if ls:
            verdict = "works" if ls["ok"] else f"**fails**: {ls.get('problem')} at {ls.get('stage')}"
            out.append(f"`Renderer(engine='egl').load_scene` of a scene (ground quad): {verdict}.\n")
        rows = []
        for key in ("tiny_marker", "egl_marker"):
            m = egl.get(key)
            for c in (m or {}).get("cameras", []):
                err = c["max_error_px"] if c["max_error_px"] is None else f"{c['max_error_px']:.3f}"
                rows.append([m["engine"], c["camera"], str(m["pixel_shift"]), err, str(c["mean_offset_px"]),
                             c["depth_ok"], c["pass"]])
        if rows:
            out.append("Marker check (5 markers per camera, tolerance 0.5 px):\n")
            out.append(_table(["engine", "camera", "principal-point shift", "max error px", "mean offset (du, dv) px",
                               "depth ok", "pass"], rows))
    ren = S.get("render", {}).get("results", {})
    if ren.get("rows"):
        out.append("## Rendering: TinyRenderer against EGL, same scenes and poses\n")
        rows = []
        for x in ren["rows"]:
            t, e, d = x.get("tiny") or {}, x.get("egl") or {}, x.get("diff") or {}
            rows.append([x["px"], t.get("frame_ms"), t.get("rgb_ms"), e.get("frame_ms"), e.get("rgb_ms"),
                         fmt(x.get("speedup_frame"), 2), t.get("load_scene_ms"), e.get("load_scene_ms"), d.get("mad"),
                         d.get("mad_first_scene"), d.get("mad_later_scenes"), pct(d.get("seg_agreement"))])
        out.append(_table(["px", "tiny ms/frame (rgb+seg)", "tiny rgb ms", "EGL ms/frame (rgb+seg)", "EGL rgb ms",
                           "speed-up", "tiny load_scene ms", "EGL load_scene ms", "MAD (0-255)", "MAD scene 1",
                           "MAD later scenes", "seg agreement"], rows))
        fr = ren.get("fresh_renderer")
        if fr and fr.get("diff"):
            out.append(f"EGL with a fresh renderer per scene at {fr['px']} px: MAD {fr['diff']['mad']:.1f} "
                       f"(by scene {fr['diff']['mad_by_scene']}), {fr['egl']['frame_ms']:.1f} ms/frame.\n")
            ru = fr.get("reused_vs_fresh")
            if ru:
                out.append(f"The reused EGL renderer against the fresh ones: MAD {ru['mad']:.3f} (largest frame "
                           f"{ru['mad_max']:.3f}, by scene {ru['mad_by_scene']}).\n")
    tr = S.get("train", {}).get("results", {})
    if tr.get("rows"):
        out.append(f"## Training step ({tr.get('device')})\n")
        out.append(_table(["network", "px", "amp", "batch", "samples/s", "step ms", "first step s", "peak MiB",
                           "finite"], [[x["net"], x["px"], x["amp"], x["batch"], x.get("samples_per_s"),
                                        x.get("step_ms"), x.get("first_step_s"), x.get("peak_mib"),
                                        x.get("finite_loss", x.get("error", "-"))] for x in tr["rows"]]))
        if tr.get("largest_batch"):
            out.append(_table(["network", "px", "amp", "largest batch", "first OOM", "stopped by", "peak MiB",
                               "samples/s there"],
                              [[x["net"], x["px"], x["amp"], x.get("largest_fitting"), x.get("first_oom"),
                                x.get("stopped_by", x.get("error")), x.get("peak_mib_at_largest"),
                                x.get("samples_per_s_at_largest")] for x in tr["largest_batch"]]))
    inf = S.get("inference", {}).get("results", {})
    if inf.get("rows"):
        out.append(f"## Inference, batch 1 ({inf.get('device')})\n")
        out.append(_table(["network", "px", "precision", "forward ms", "act ms", "act FPS", "outside network ms",
                           ">= 30 FPS", ">= 50 Hz"],
                          [[x["net"], x["px"], x["precision"], x.get("forward_ms"), x.get("act_ms"), x.get("act_fps"),
                            x.get("act_outside_network_ms"), x.get("real_time", {}).get("camera 30 FPS"),
                            x.get("real_time", {}).get("benchmark loop 50 Hz")] for x in inf["rows"]]))
    fit = S.get("fit", {}).get("results", {})
    if fit:
        c = fit.get("comparison", {})
        out.append("## cnstrain fit and resume\n")
        out.append(f"tiny-P, {fit.get('amp')} on {fit.get('device')}, {fit.get('steps')} steps, resumed at step "
                   f"{fit.get('resumed_at')}: bit-exact **{fmt(c.get('bit_exact'))}** "
                   f"(losses {fmt(c.get('losses_equal'))}, "
                   f"weights {fmt(c.get('weights_equal'))}, optimiser {fmt(c.get('optimizer_equal'))}, scaler "
                   f"{fmt(c.get('scaler_equal'))}; max weight difference {c.get('max_abs_weight_diff')}); runs "
                   f"{fit.get('run_a_s')} s and {fit.get('run_b_s')} s."
                   + (f" Uninterrupted runs agree: {fit['uninterrupted_runs_agree']}."
                      if "uninterrupted_runs_agree" in fit else "")
                   + "".join(f" {fit[k]}" for k in ("run_a_problem", "run_b_problem") if fit.get(k)) + "\n")
    ddp = S.get("ddp", {}).get("results", {})
    if ddp:
        verdict = "works" if ddp.get("ok") else f"**fails**: {ddp.get('problem') or ddp.get('error')}"
        out.append(f"## DDP\n\nbackend {ddp.get('backend')}: {verdict}"
                   + (f" (nccl {ddp['nccl_version']})" if ddp.get("nccl_version") else "") + ".\n")
    gen = S.get("datagen", {}).get("results", {})
    if gen.get("rows"):
        out.append(f"## Data generation ({gen.get('px')} px, paper recipe, {gen.get('workers')} workers)\n")
        out.append(_table(["renderer", "pairs/s steady", "pairs/s wall", "render share", "ms/pair/worker",
                           f"paper dataset ({gen.get('paper_pairs')} pairs) h", "failed workers", "note"],
                          [[x["renderer"], x.get("pairs_per_s_steady"), x.get("pairs_per_s_wall"),
                            pct(x.get("render_share")),
                            x.get("ms_per_pair_per_worker"), x.get("paper_dataset_hours"), x.get("failed_workers"),
                            (x.get("note") or "")
                            + ("; " + "; ".join(x["problems"]) if x.get("problems") else "")]
                           for x in gen["rows"]]))
    est = S.get("estimate", {}).get("results", {})
    if est.get("training"):
        out.append("## Estimates\n")
        out.append(_table(["recipe", "network", "px", "amp", "steps x batch", "samples/s", "hours"],
                          [[x["recipe"], x["network"], x["px"], x["amp"], f"{x['steps']} x {x['batch']}",
                            x.get("samples_per_s"), x.get("hours") if x.get("hours") is not None else x.get("reason")]
                           for x in est["training"]]))
    if rep.get("skipped"):
        out.append("## Skipped\n")
        out.append("".join(f"- {s['part']}: {s['reason']}\n" for s in rep["skipped"]))
    return "\n".join(out)


# ------------------------------------------------------------------------------ main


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
        return child_main(a.child, json.loads(a.child_args), a.child_out)
    unknown = [s for s in a.sections.split(",") if s.strip() and s.strip() not in SECTIONS]
    if unknown:
        ap.error(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    return Runner(a).run()


if __name__ == "__main__":
    sys.exit(main())
