"""What one run measures: the sections, their budgets, the networks and sizes of each plan."""

from __future__ import annotations

import dataclasses
import re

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
