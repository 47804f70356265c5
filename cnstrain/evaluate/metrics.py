"""Benchmark statistics: success rate with a Wilson interval, error and step statistics."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_std(values) -> dict:
    """{"mean", "std", "n"} (population std; None for no values)."""
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


INITIAL_RE_BINS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0)
"""Edges of the initial rotation error bins of ``success_by_initial_re``."""


def success_by_initial_re(records: list[dict]) -> list[dict]:
    """Successes by the episodes' initial rotation error: [{"lo", "hi", "successes",
    "episodes"}] over INITIAL_RE_BINS_DEG (the last bin includes 180)."""
    edges, rows = INITIAL_RE_BINS_DEG, []
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = k == len(edges) - 2
        inside = [r for r in records if "initial_re_deg" in r
                  and lo <= r["initial_re_deg"] and (r["initial_re_deg"] <= hi if last else r["initial_re_deg"] < hi)]
        rows.append({"lo": lo, "hi": hi, "successes": sum(1 for r in inside if r["success"]), "episodes": len(inside)})
    return rows


GROUND_KINDS = ("noise", "checker", "stripes", "gradient", "blobs", "cells", "image", "flat")
"""What ``scene_traits`` calls a ground: its procedural pattern (cnsdata.sim.textures.PATTERNS),
"image" for any image file, "flat" for no texture; in this order in the tables."""
OBJECT_BINS = ((1, 1), (2, 3), (4, None))
"""Bins of the number of objects in a scene for ``success_by_scene`` (inclusive; None: no top)."""


def scene_traits(spec) -> dict:
    """What a scene (cnsdata.sim.scene.SceneSpec) offers a matcher, for breaking results down:
    {"ground": one of GROUND_KINDS, "objects": how many objects stand on it}. A periodic ground
    (checker, stripes) under a single object leaves few patches that only one place matches."""
    t = spec.ground.texture
    ground = "flat" if t is None else (t.pattern if t.kind == "procedural" else "image")
    return {"ground": ground, "objects": len(spec.objects)}


def object_bin_label(lo: int, hi: int | None) -> str:
    return f"{lo}+" if hi is None else (str(lo) if lo == hi else f"{lo}-{hi}")


OBJECT_BIN_LABELS = tuple(object_bin_label(lo, hi) for lo, hi in OBJECT_BINS)
"""The OBJECT_BINS as the tables name them: "1", "2-3", "4+"."""


def object_bin(n: int) -> str | None:
    """The label of the OBJECT_BINS bin holding ``n`` objects (None for none: no scene)."""
    return next((object_bin_label(lo, hi) for lo, hi in OBJECT_BINS if n >= lo and (hi is None or n <= hi)), None)


def ground_order(names) -> list[str]:
    """The ground kinds among ``names``, in GROUND_KINDS order, then any this list does not know."""
    names = set(names)
    return [k for k in GROUND_KINDS if k in names] + sorted(names - set(GROUND_KINDS))


def success_by_scene(records: list[dict]) -> dict | None:
    """Successes by the episodes' scene traits (the ``ground`` and ``objects`` fields of
    :func:`scene_traits`): {"ground": [{"name", "successes", "episodes"}] for each kind present,
    in :func:`ground_order`; "objects": the same for each OBJECT_BINS bin}. None when a record
    lacks the traits (results written before they were recorded)."""
    if not records or any("ground" not in r or "objects" not in r for r in records):
        return None

    def row(name, inside):
        return {"name": name, "successes": sum(1 for r in inside if r["success"]), "episodes": len(inside)}

    ground = [row(k, [r for r in records if r["ground"] == k]) for k in ground_order(r["ground"] for r in records)]
    objects = [row(b, [r for r in records if object_bin(r["objects"]) == b]) for b in OBJECT_BIN_LABELS]
    return {"ground": ground, "objects": objects}


def speed_ratio_summary(records: list[dict]) -> dict | None:
    """The episodes' ``speed_ratio`` (:func:`cnstrain.evaluate.loop.speed_ratio`): their median
    and how many episodes had one; None where none had (results written before it was
    recorded, or no step heading the expert's way)."""
    values = [r["speed_ratio"] for r in records if r.get("speed_ratio") is not None]
    if not values:
        return None
    return {"median": float(np.median(values)), "episodes": len(values)}


def summarise(records: list[dict]) -> dict:
    """The summary of per-episode records (see :meth:`EpisodeResult.record`)."""
    n = len(records)
    ok = [r for r in records if r["success"]]
    lo, hi = wilson_interval(len(ok), n)
    act_s = sum(r["act_seconds"] for r in records)
    calls = sum(r["steps"] for r in records)
    reasons: dict[str, int] = {}
    for r in records:
        reasons[r["stop_reason"]] = reasons.get(r["stop_reason"], 0) + 1
    return {
        "episodes": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "success_rate_ci95": [lo, hi],
        "te_mm": {"success": mean_std(r["te_mm"] for r in ok), "all": mean_std(r["te_mm"] for r in records)},
        "re_deg": {"success": mean_std(r["re_deg"] for r in ok), "all": mean_std(r["re_deg"] for r in records)},
        "steps": {"success": mean_std(r["steps"] for r in ok), "all": mean_std(r["steps"] for r in records)},
        "path_ratio": mean_std(r["path_ratio"] for r in records if "path_ratio" in r),
        "speed_ratio": speed_ratio_summary(records),
        "converged_seconds": mean_std(r["steps"] * r.get("dt", 0.02) for r in ok),
        "fps": calls / act_s if act_s > 0 else None,
        "policy_calls": calls,
        "failed_steps": sum(r["failed_steps"] for r in records),
        "out_of_view_steps": sum(r.get("out_of_view_steps", 0) for r in records),
        "episodes_out_of_view": sum(1 for r in records if r.get("out_of_view_steps", 0) > 0),
        "stop_reasons": dict(sorted(reasons.items())),
        "below_ground": reasons.get("below_ground", 0),
        "success_by_initial_re": success_by_initial_re(records),
        **({} if (scenes := success_by_scene(records)) is None else {"success_by_scene": scenes}),
    }
