"""Real cnstrain fit runs of tiny-P: 2N steps against a run cut back to N and resumed, bit for bit."""

from __future__ import annotations

import contextlib
import io
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..children import run_cmd
from ..plan import QUICK_FIT_NET
from ..util import ROOT, now

if TYPE_CHECKING:
    from ..runner import Runner, Section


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
