"""cnstrain ablate: S, P and M trained for the same steps and seeds; table and plot written."""

import json
from pathlib import Path

import cv2

from cnstrain.ablate import ablate
from cnstrain.train import read_metrics

ROOT = Path(__file__).resolve().parents[2]


def test_ablation_runs_every_variant_and_seed_and_summarises(tiny32_dataset, tmp_path):
    data = tiny32_dataset
    small = ["model.image_size=32", "model.width=32", "model.depth=1", "model.heads=2", "model.matching_layers=['self','cross']",
             "model.anchors=2", "model.fine_width=8", "model.controller_width=32", "model.controller_depth=1",
             "train.batch_size=4", "train.steps=4", "train.log_every=1", "train.val_every=2", "train.val_batches=1",
             "train.checkpoint_every=4", "train.threads=1", "schedule.warmup_steps=1", f'data.sources=[{{path="{data}"}}]']
    recipe = tmp_path / "abl.toml"
    variants = ", ".join(f'"{ROOT}/recipes/train/tiny-{v}.toml"' for v in "PSM")
    recipe.write_text(f'name = "t"\nvariants = [{variants}]\nseeds = [0, 1]\nreport_steps = [2, 4]\nsmooth = 1\n'
                      f"overrides = {json.dumps(small)}\n")
    out = tmp_path / "out"
    table = ablate(recipe, out, progress=False)
    assert set(table) == {"tiny-P", "tiny-S", "tiny-M"}
    for variant, t in table.items():
        losses = [next(r["loss"] for r in read_metrics(out / "runs" / f"{variant}-seed{s}") if r.get("step") == 4 and "loss" in r) for s in (0, 1)]
        assert abs(t["train_loss"]["4"]["mean"] - sum(losses) / 2) < 1e-9 and t["train_loss"]["4"]["n"] == 2
        assert t["val_loss"]["4"]["n"] == 2
        vals = [[r for r in read_metrics(out / "runs" / f"{variant}-seed{s}") if r.get("step") == 4 and "val_loss" in r][0] for s in (0, 1)]
        for part in ("val_loss_norm", "val_loss_dir"):
            assert abs(t[part]["4"]["mean"] - sum(v[part] for v in vals) / 2) < 1e-9
        assert abs(t["val_loss"]["4"]["mean"] - t["val_loss_norm"]["4"]["mean"] - t["val_loss_dir"]["4"]["mean"]) < 1e-6
    assert "| tiny-P |" in (out / "ablation.md").read_text()
    assert json.loads((out / "ablation.json").read_text())["seeds"] == [0, 1]
    img = cv2.imread(str(out / "ablation.png"))
    assert img is not None and img.std() > 5
    # Run again: every run is complete, nothing retrains, the same table comes back.
    assert ablate(recipe, out, progress=False) == table
