"""gpu_check.md: the report's tables, from gpu_check.json's content."""

from __future__ import annotations

from .util import fmt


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
