"""What a run starts from: the run directory's recipe (:func:`check_recipe`) and, for a
fine-tuning run, other weights (:func:`init_weights`)."""

from __future__ import annotations

import json
from pathlib import Path

from cnsdata.config import from_dict
from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_text

from ..checkpoint import model_file
from ..model import CNSNet
from ..recipe import TrainRecipe, recipe_differences


def check_recipe(run_dir: Path, recipe: TrainRecipe, main: bool) -> None:
    """Refuse a recipe other than the one ``run_dir`` was started with (``recipe.json``), the
    differing keys listed in the UserError; keys added since take their defaults, as the run
    had them. A new run directory gets the recipe written (by the ``main`` rank).
    ``recipe.json`` is ``recipe.to_dict()``, indented, keys sorted."""
    path = run_dir / "recipe.json"
    if path.exists():
        started = json.loads(path.read_text())
        try:  # keys added since the run started take their defaults, as the run had them
            started = from_dict(TrainRecipe, started, path).to_dict()
        except UserError:
            pass  # keys that no longer exist: compare as stored, and list them
        diff = recipe_differences(started, recipe.to_dict())
        if diff:
            raise UserError(f"was started with a different recipe; differing keys: {', '.join(diff)}", run_dir)
    elif main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(recipe.to_dict(), indent=1, sort_keys=True))


def init_weights(model: CNSNet, source: str, modules: tuple[str, ...] = ()) -> list[str]:
    """Load the weights of ``source`` (run dir, checkpoint or safetensors) into ``model``: all
    of them, or those of the top-level ``modules`` only. A module the source has none of (a
    refiner new to the model) keeps its initialisation; returns those modules' names. A module
    the source has in part, or with other shapes, is a UserError naming the file."""
    from safetensors.torch import load_file

    path = model_file(source)
    state = load_file(str(path))
    own = model.state_dict()

    def top(key: str) -> str:
        return key.split(".", 1)[0]

    if modules:
        state = {k: v for k, v in state.items() if top(k) in modules}
    wanted = {k for k in own if not modules or top(k) in modules}
    absent = sorted({top(k) for k in wanted - set(state)})
    partial = [m for m in absent if any(top(k) == m for k in state)] + [m for m in modules if m in absent]
    unexpected = sorted(set(state) - set(own))
    try:
        if partial or unexpected:
            raise ValueError(f"module {(partial or unexpected)[0].split('.')[0]!r} "
                             + ("is missing or incomplete" if partial else "is not in this model"))
        model.load_state_dict(state, strict=False)
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"train.init_from: weights do not fit this recipe's model ({first})", path) from None
    return absent


def load_initial_weights(model: CNSNet, recipe: TrainRecipe) -> list[str]:
    """``train.init_from`` (all modules), then each ``train.init_modules`` entry
    ("module=source", that module only), into ``model``. Returns the modules that none of them
    had and that keep their fresh initialisation."""
    t = recipe.train
    fresh = init_weights(model, t.init_from) if t.init_from else []
    for entry in t.init_modules:
        name, _, source = (part.strip() for part in entry.partition("="))
        init_weights(model, source, (name,))
        fresh = [m for m in fresh if m != name]
    return fresh
