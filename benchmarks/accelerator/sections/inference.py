"""Frames per second of NeuralPolicy.act and of the bare forward pass, against real-time rates."""

from __future__ import annotations

import statistics
from typing import TYPE_CHECKING

import numpy as np

from ..plan import REALTIME_FPS
from ..util import describe_exc, now
from .train import _free, _sync, build_model, net_recipe

if TYPE_CHECKING:
    from ..runner import Runner, Section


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
