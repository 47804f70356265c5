"""pybullet's EGL plugin: does it load, on what GL renderer, does the exact-pinhole marker check
hold under it and under TinyRenderer, does the project's Renderer(engine='egl') survive a scene."""

from __future__ import annotations

import dataclasses
import re
from typing import TYPE_CHECKING

import numpy as np

from ..children import _flush_c_stdio
from ..plan import MARKER_TOLERANCE_PX, SOFTWARE_GL
from ..util import now

if TYPE_CHECKING:
    from ..runner import Runner, Section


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
