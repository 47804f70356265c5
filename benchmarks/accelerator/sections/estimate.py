"""The paper recipe's wall clock and the paper dataset's generation time, from the measured rates."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..util import ROOT

if TYPE_CHECKING:
    from ..runner import Runner, Section


def section_estimate(run: Runner, sec: Section):
    from cnstrain.recipe import load_train_recipe

    r, secs = sec.results, run.report["sections"]
    train_rows = secs.get("train", {}).get("results", {}).get("rows", [])
    items = []
    for name, net in (("paper-P", "paper-P"), ("paper-P", "paper-P+ViT-B/16"), ("cpu-P", "cpu-P")):
        rec = load_train_recipe(ROOT / f"recipes/experiments/train/{name}.toml")
        t, size = rec.train, rec.model.image_size
        amp = t.amp
        row = next((x for x in train_rows if x.get("net") == net and x.get("px") == size and x.get("amp") == amp
                    and x.get("samples_per_s")), None)
        item = {"recipe": f"recipes/experiments/train/{name}.toml", "network": net, "px": size, "amp": amp, "steps": t.steps,
                "batch": t.batch_size * t.grad_accum}
        if row is None:
            item["reason"] = f"{net} at {size} px with {amp} was not measured on this machine"
        else:
            per_sample = 1.0 / row["samples_per_s"]
            scale = row["batch"] / item["batch"]  # measured at another batch: per-sample cost carried over
            item.update(measured_batch=row["batch"], samples_per_s=row["samples_per_s"],
                        hours=t.steps * item["batch"] * per_sample / 3600,
                        note="optimiser steps only (no loader, validation, checkpoints)"
                        + ("" if scale == 1 else f"; measured at batch {row['batch']}"))
        items.append(item)
    r["training"] = items
    gen = secs.get("datagen", {}).get("results", {})
    r["generation"] = [{"renderer": x["renderer"], "px": x["px"], "workers": x["workers"],
                        "pairs_per_s": x.get("pairs_per_s_steady"), "paper_pairs": gen.get("paper_pairs"),
                        "paper_dataset_hours": x.get("paper_dataset_hours"), "note": x.get("note")}
                       for x in gen.get("rows", []) if x.get("pairs_per_s_steady")]
    inf = secs.get("inference", {}).get("results", {}).get("rows", [])
    r["real_time"] = [{"net": x["net"], "px": x["px"], "precision": x["precision"], "act_fps": x["act_fps"],
                       **x["real_time"]} for x in inf if "act_fps" in x]
    return "ok"
