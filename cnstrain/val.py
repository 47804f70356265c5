"""``cnstrain val RECIPE WEIGHTS [WEIGHTS ...]``: a training recipe's validation loss for saved
weights (run directories, checkpoints or model.safetensors files).

The same measurement ``cnstrain fit`` logs as ``val_loss``: the first ``train.val_batches``
batches of the val split of the recipe's ``[[data.sources]]``, in file order, without
augmentation. Useful to compare runs trained on other data on one common split, e.g. a DAgger
run and an offline one on the offline val pairs.
"""

from __future__ import annotations

import json

import torch

from cnsdata.errors import UserError

from .checkpoint import model_file
from .model import load_model
from .recipe import load_train_recipe
from .train import Streams, validation_loss


def val_losses(recipe_path: str, weights: list[str], overrides: list[str] = ()) -> list[dict]:
    recipe = load_train_recipe(recipe_path, list(overrides))
    paths = [model_file(w) for w in weights]  # a wrong path fails before any data is read
    streams = Streams(recipe, 0, 1)
    out = []
    for path in paths:
        model = load_model(path)
        if model.config.image_size != recipe.model.image_size:
            raise UserError(f"weights are for {model.config.image_size} px images, the recipe's model for {recipe.model.image_size}", path)
        v = validation_loss(model, streams.val_iter, recipe, torch.device("cpu"))
        if v is None:
            raise UserError("the recipe's data sources have no val samples", recipe_path)
        out.append({"weights": str(path), **v})
    return out


def configure_parser(p) -> None:
    p.add_argument("recipe", help="training recipe whose data and validation settings to use")
    p.add_argument("weights", nargs="+", help="run directory, checkpoint folder or model.safetensors")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a recipe value")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


def run(args) -> int:
    for row in val_losses(args.recipe, args.weights, args.set):
        if args.json:
            print(json.dumps(row))
        else:
            print(f"{row['weights']}: val_loss {row['val_loss']:.4f} (norm {row['val_loss_norm']:.4f}, dir {row['val_loss_dir']:.4f})")
    return 0
