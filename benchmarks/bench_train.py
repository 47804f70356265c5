"""Training throughput: samples per second of one optimiser step (forward, loss, backward,
AdamW) for the cpu recipe's network, fp32 against bf16 autocast, on this CPU (and fp16 with a
grad scaler on a GPU when one is there).

Run: .venv/bin/python benchmarks/bench_train.py [--recipe recipes/experiments/train/cpu-P.toml] [--steps 10]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time

import torch

from cnstrain.losses import servo_loss
from cnstrain.model import CNSNet
from cnstrain.recipe import load_train_recipe


def measure(recipe, amp: str, device: str, steps: int, batch: int) -> float:
    torch.manual_seed(0)
    model = CNSNet(recipe.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    scaler = torch.amp.GradScaler(device, enabled=amp == "fp16")
    s = recipe.model.image_size
    x = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, device=device)
    y = torch.randn(batch, 6, device=device)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
    ctx = (lambda: torch.autocast(device, dtype=dtype)) if dtype else contextlib.nullcontext

    def step():
        with ctx():
            out = model(x, x.flip(0))
        loss, _, _ = servo_loss(out, y)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)

    for _ in range(2):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    return steps * batch / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--recipe", default="recipes/experiments/train/cpu-P.toml")
    ap.add_argument("--steps", type=int, default=10)
    a = ap.parse_args()
    r = load_train_recipe(a.recipe)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; recipe {a.recipe} ({r.model.image_size} px, batch {r.train.batch_size})")
    modes = [("cpu", "off"), ("cpu", "bf16")]
    if torch.cuda.is_available():
        modes += [("cuda", "off"), ("cuda", "bf16"), ("cuda", "fp16")]
    base = None
    for device, amp in modes:
        sps = measure(r, amp, device, a.steps, r.train.batch_size)
        base = base or sps
        print(f"{device:5s} amp={amp:5s} {sps:8.1f} samples/s  ({sps / base:.2f}x cpu fp32)")


if __name__ == "__main__":
    main()
