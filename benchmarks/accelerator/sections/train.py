"""One optimiser step of the cpu-P and paper-P networks per precision and size; the largest batch."""

from __future__ import annotations

import dataclasses
import gc
import statistics
from typing import TYPE_CHECKING

import numpy as np

from ..plan import NETWORKS
from ..util import ROOT, describe_exc, now

if TYPE_CHECKING:
    from ..runner import Runner, Section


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
