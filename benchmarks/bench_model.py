"""Speed and memory of the policy network. Prints its figures; results go to docs/performance.md.

1. P, the splat onto K x K anchors: the separable matmul version the network uses against a
   vectorised particle-to-grid scatter (index_add), for 8x8, 14x14 and 32x32 patch grids and
   K in {8, 16, 32}: median time per call and peak memory of one call.
   Memory: on the CPU, each case runs once in a fresh subprocess and reports the growth of the
   process's peak resident set (VmHWM) over its resident set just before the call (inputs
   already allocated; the output P is included); on a GPU, torch.cuda.max_memory_allocated
   over the call.
2. The network: forward time at 128, 224 and 512 px (batch 1), the policy's frames per second
   (NeuralPolicy.act: resize, network, denormalisation, gravity centres, hybrid law), and P's
   share of the forward pass (target < 10 % at 224 px).
3. The sub-patch refiner (model.refine), its Lucas-Kanade polish (model.refine_lk) and the
   ground-plane polish (model.refine_plane): forward and policy time at 128 px with and without
   them, on a textured pair related by a known homography (so that ECC aligns it, as on a
   rendered pair; on random noise it would fail early and fall back).

    .venv/bin/python benchmarks/bench_model.py            # everything (a few minutes on 2 cores)
    .venv/bin/python benchmarks/bench_model.py --quick    # fewer repeats, smoke test
    .venv/bin/python benchmarks/bench_model.py --threads 1  # steadier on a shared machine
    .venv/bin/python benchmarks/bench_model.py --only refine --threads 1  # one section
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from cnstrain.model import CNSNet, ModelConfig  # noqa: E402
from cnstrain.model.representation import representation_P, splat_to_anchors, splat_to_anchors_scatter  # noqa: E402

VARIANTS = {"separable": splat_to_anchors, "scatter": splat_to_anchors_scatter}
GRIDS = (8, 14, 32)
ANCHORS = (8, 16, 32)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def median_times(fns: dict, device, repeats: int, min_time: float = 0.0) -> dict:
    """Median seconds per call of each function, after one warm-up call each. The functions
    are interleaved within every repeat, so on a shared, noisy machine their ratios are fair."""
    for fn in fns.values():
        fn()
    sync(device)
    times = {k: [] for k in fns}
    start = time.perf_counter()
    while len(times[next(iter(fns))]) < repeats or (time.perf_counter() - start < min_time and len(times[next(iter(fns))]) < 1000):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            sync(device)
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def random_scores(B, n, device, seed=0):
    """Random rows summing to 1, built in place (no temporary larger than S itself)."""
    gen = torch.Generator(device=device).manual_seed(seed)
    S = torch.rand(B, n * n, n * n, device=device, generator=gen)
    return S.div_(S.sum(-1, keepdim=True))


def _status_mib(field: str) -> float:
    """VmRSS (now) or VmHWM (peak) of this process image, MiB. VmHWM, unlike ru_maxrss, does
    not inherit the parent's resident set across fork + exec."""
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith(field + ":"))
    return int(line.split()[1]) / 1024


def peak_memory_child(variant: str, n: int, K: int, B: int) -> None:
    """Child process: one call, print the peak growth in MiB."""
    torch.set_num_threads(1)
    S = random_scores(B, n, torch.device("cpu"))
    before = _status_mib("VmRSS")
    with torch.no_grad():
        P = VARIANTS[variant](S, (n, n), K)
    peak = _status_mib("VmHWM")
    del P
    print(json.dumps({"peak_mib": peak - before}))


def peak_memory(variant, n, K, B, device) -> float:
    if device.type == "cuda":
        S = random_scores(B, n, device)
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        with torch.no_grad():
            VARIANTS[variant](S, (n, n), K)
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    out = subprocess.run([sys.executable, __file__, "--child", variant, str(n), str(K), str(B)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"]


def bench_splat(device, B, repeats):
    print(f"\n## P: separable matmul vs index_add scatter (batch {B}, fp32, {device.type})\n")
    print("| patches | K | separable ms | scatter ms | speed-up | separable peak MiB | scatter peak MiB |")
    print("|---|---|---|---|---|---|---|")
    for n in GRIDS:
        S = random_scores(B, n, device)
        for K in ANCHORS:
            with torch.no_grad():
                t = median_times({v: (lambda f=f: f(S, (n, n), K)) for v, f in VARIANTS.items()}, device, repeats)
            m = {v: peak_memory(v, n, K, B, device) for v in VARIANTS}
            print(f"| {n}x{n} | {K} | {1e3 * t['separable']:.3f} | {1e3 * t['scatter']:.2f} | "
                  f"{t['scatter'] / t['separable']:.0f}x | {m['separable']:.1f} | {m['scatter']:.1f} |", flush=True)


def random_images(B, size, device, seed):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (B, 3, size, size), dtype=torch.uint8, generator=gen).to(device) for _ in range(2)]


def bench_network(device, repeats, amp):
    from cnsdata.control.policy import Observation
    from cnsdata.geometry import Intrinsics
    from cnstrain.policy import NeuralPolicy

    dtype = "bf16 autocast" if amp else "fp32"
    print(f"\n## Network and policy (default ModelConfig at each size, batch 1, {dtype}, {device.type})\n")
    print("| image px | patches | forward ms | of which P ms | P share | policy act ms | policy FPS |")
    print("|---|---|---|---|---|---|---|")
    for size in (128, 224, 512):
        torch.manual_seed(0)
        model = CNSNet(ModelConfig(image_size=size)).to(device).eval()
        cur, des = random_images(1, size, device, seed=size)
        n = size // 16
        ctx = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if amp else torch.no_grad

        def forward():
            with torch.inference_mode(), ctx():
                model(cur, des)

        with torch.inference_mode():
            S = model(cur, des).scores

        def splat():
            with torch.inference_mode():
                representation_P(S, (n, n), model.config.anchors)

        rng = np.random.default_rng(0)
        obs = Observation(rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                          rng.integers(0, 256, (size, size, 3), dtype=np.uint8), Intrinsics.canonical(size), 1.0)
        policy = NeuralPolicy(model, device=device, amp=amp)
        t = median_times({"forward": forward, "P": splat, "act": lambda: policy.act(obs)}, device, repeats, min_time=3.0)
        t_fwd, t_p, t_act = t["forward"], t["P"], t["act"]
        print(f"| {size} | {n}x{n} | {1e3 * t_fwd:.1f} | {1e3 * t_p:.3f} | {100 * t_p / t_fwd:.1f} % | "
              f"{1e3 * t_act:.1f} | {1 / t_act:.1f} |", flush=True)
    params = sum(p.numel() for p in CNSNet(ModelConfig()).parameters())
    print(f"\nDefault ModelConfig: {params / 1e6:.2f} M parameters, K = {ModelConfig().anchors}.")


def textured_pair(size: int, seed: int = 0):
    """Two uint8 RGB images [size, size, 3]: blurred noise at three scales, and the same under a
    small homography (a few degrees of turn and tilt, a few pixels of shift)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size))
    for sigma, amp in ((1.5, 60.0), (4.0, 80.0), (10.0, 90.0)):
        img += amp * sigma * cv2.GaussianBlur(rng.standard_normal((size, size)), (0, 0), sigma)
    cur = np.repeat(np.clip(128 + img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    c, th = (size - 1) / 2, np.radians(6.0)
    A = 1.05 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    H = np.eye(3)
    H[:2, :2], H[:2, 2], H[2, :2] = A, np.array([c, c]) - A @ np.array([c, c]) + 3.0, (2e-4, -1e-4)
    return cur, cv2.warpPerspective(cur, H, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def bench_refine(device, repeats):
    """The sub-patch refiner's cost (model.refine, 40 px crops), its Lucas-Kanade polish
    (model.refine_lk) and the ground-plane polish (model.refine_plane): forward and act at
    128 px, batch 1, without and with them, timed side by side on one textured pair."""
    from cnsdata.control.policy import Observation
    from cnsdata.geometry import Intrinsics
    from cnstrain.policy import NeuralPolicy

    print("\n## The refiner's cost (128 px, batch 1, fp32)\n")
    print("| model | parameters | forward ms | policy act ms | policy FPS |")
    print("|---|---|---|---|---|")
    size, base = 128, None
    cur_img, des_img = textured_pair(size)
    cur, des = (torch.from_numpy(im).permute(2, 0, 1)[None].to(device) for im in (cur_img, des_img))
    obs = Observation(cur_img, des_img, Intrinsics.canonical(size), 1.0)
    for name, keys in (("no refiner", {}), ("refine", dict(refine=True)), ("refine + refine_lk", dict(refine=True, refine_lk=True)),
                       ("refine + refine_lk + refine_plane", dict(refine=True, refine_lk=True, refine_plane=True))):
        torch.manual_seed(0)
        model = CNSNet(ModelConfig(image_size=size, **keys)).to(device).eval()
        policy = NeuralPolicy(model, device=device)

        def forward():
            with torch.inference_mode():
                model(cur, des)

        t = median_times({"forward": forward, "act": lambda: policy.act(obs)}, device, repeats, min_time=3.0)
        params = sum(p.numel() for p in model.parameters())
        base = base or t["forward"]
        print(f"| {name} | {params / 1e6:.2f} M | {1e3 * t['forward']:.1f} "
              f"({t['forward'] / base:.2f}x) | {1e3 * t['act']:.1f} | {1 / t['act']:.1f} |", flush=True)


def machine(device) -> str:
    from machine import cpu_model

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    gpu = f", GPU {torch.cuda.get_device_name()}" if device.type == "cuda" else ", no GPU"
    return (f"{cpu_model()} ({torch.backends.cpu.get_cpu_capability()}), {os.cpu_count()} cores, {mem:.0f} GiB{gpu}; "
            f"torch {torch.__version__}, {torch.get_num_threads()} threads")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batch", type=int, default=4, help="batch of the P benchmark")
    p.add_argument("--quick", action="store_true", help="few repeats (smoke test)")
    p.add_argument("--amp", action="store_true", help="also time the network under bf16 autocast")
    p.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (default: torch's choice). On a shared machine 1 is "
                        "steadier: a busy core stalls every parallel op of a 2-thread run")
    p.add_argument("--only", choices=("splat", "network", "refine"), help="run one section only")
    p.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        v, n, K, B = a.child
        return peak_memory_child(v, int(n), int(K), int(B))
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    repeats = 3 if a.quick else 10
    print(f"# bench_model: {machine(device)}")
    if a.only in (None, "splat"):
        bench_splat(device, a.batch, repeats)
    if a.only in (None, "network"):
        bench_network(device, repeats, amp=False)
    if a.only in (None, "refine"):
        bench_refine(device, repeats)
    if a.amp and a.only in (None, "network"):
        bench_network(device, repeats, amp=True)


if __name__ == "__main__":
    main()
