"""Rendering speed of TinyRenderer and EGL on the same scenes and poses, and how their images differ."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..children import _flush_c_stdio
from ..util import now

if TYPE_CHECKING:
    from ..runner import Runner, Section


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
