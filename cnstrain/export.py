"""``cnstrain export RUN --out DIR``: a trained policy as a small, self-describing folder.

The folder holds what a user needs to run the policy and to know where it came from:

* ``model.safetensors``: the weights (fp16 by default, half the size; they load into the
  fp32 network, and the policy's outputs move by about 1e-3 of their size) with the model
  config in its metadata, loadable by ``cnstrain eval --policy DIR``;
* ``recipe.json``: the training recipe of the run (of the last stage, for a staged run);
* ``card.json``: the run's last step, its last validation figures, the recipe hash, each data
  source's name, size and recipe hash (the datasets' own ``dataset.json``), the ``init_from``
  chain of a staged run, and the summaries of the closed-loop results given with
  ``--results`` (``cnstrain eval`` output folders), and how the policy is meant to run: its
  arrival threshold (``--arrive``) and Kalman smoothing (``--kalman``), which ``cnstrain eval``
  applies unless told otherwise.

Every file is written atomically (a temporary file renamed into place).
"""

from __future__ import annotations

import json
from pathlib import Path

from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_bytes


def _data_sources(recipe: dict) -> list[dict]:
    from cnsdata.dataset.manifest import read_manifest
    from cnsdata.storage import open_root, parse_storage_options

    out = []
    options = parse_storage_options(recipe["data"].get("storage_options", ()))
    for src in recipe["data"]["sources"]:
        entry = {"path": src["path"], "weight": src.get("weight", 1.0)}
        try:
            m = read_manifest(open_root(src["path"], options))
            entry.update(name=m.recipe.get("name"), recipe_hash=m.recipe_hash, samples=m.num_samples)
        except UserError:
            entry["missing"] = True
        out.append(entry)
    return out


def _stages(recipe: dict) -> list[dict]:
    """The init_from chain: each earlier run's name, recipe hash and weights, with the runs its
    ``init_modules`` took parts from (``modules``: module -> that run's stage entry)."""
    from cnsdata.config import recipe_hash

    from .checkpoint import model_file

    def stage(src: str) -> tuple[dict, dict | None]:
        rj = Path(src) / "recipe.json"
        if not rj.is_file():
            return {"init_from": src}, None
        r = json.loads(rj.read_text())
        return {"run": src, "name": r.get("name"), "recipe_hash": recipe_hash(r), "weights": str(model_file(src))}, r

    chain, r = [], recipe
    while r is not None:
        parts = {}
        for entry in r["train"].get("init_modules", []):
            name, _, src = (x.strip() for x in entry.partition("="))
            parts[name] = stage(src)[0]
        if parts and chain:
            chain[-1]["modules"] = parts
        elif parts:
            chain.append({"modules": parts})
        src = r["train"].get("init_from", "")
        if not src:
            break
        entry, r = stage(src)
        chain.append(entry)
    return chain


def with_model_settings(model, settings: list[str], where: Path):
    """``model`` with ModelConfig keys changed at inference (``KEY=VALUE``, the value read as
    TOML): only keys that leave every weight's name and shape as they are (how the network runs,
    not what it learnt: ``rotation_search``, say); anything else is a UserError naming ``where``."""
    import dataclasses

    from cnsdata.config import parse_override

    from .model import CNSNet

    if not settings:
        return model
    changes = {}
    for text in settings:
        path, value = parse_override(text)
        if len(path) != 1 or path[0] not in {f.name for f in dataclasses.fields(model.config)}:
            raise UserError(f"--model {text!r}: not a model config key", where)
        changes[path[0]] = value
    try:
        config = dataclasses.replace(model.config, **changes)
    except (ValueError, TypeError) as exc:
        raise UserError(f"--model: {exc}", where) from None
    new = CNSNet(config, load_pretrained=False)
    mine, theirs = model.state_dict(), new.state_dict()
    if set(mine) != set(theirs) or any(mine[k].shape != theirs[k].shape for k in mine):
        raise UserError(f"--model {', '.join(settings)}: changes the network's weights (only settings of how it runs can change here)", where)
    new.load_state_dict(mine)
    return new.to(next(model.parameters()).dtype).eval()


def closed_loop_entries(results: list[str]) -> list[dict]:
    """The card's ``closed_loop`` rows from ``cnstrain eval`` output directories: set, label,
    successes of episodes, TE and RE over the successes. A directory without results.json is a
    UserError naming it."""
    closed = []
    for d in results:
        p = Path(d) / "results.json"
        if not p.is_file():
            raise UserError("no results.json here (not a cnstrain eval output directory)", d)
        res = json.loads(p.read_text())
        s = res["summary"]
        closed.append({"bench": res["bench"]["name"], "label": res["label"], "successes": s["successes"],
                       "episodes": s["episodes"], "te_mm_success": s["te_mm"]["success"],
                       "re_deg_success": s["re_deg"]["success"]})
    return closed


def export_policy(run: str | Path, out: str | Path, results: list[str] = (), half: bool = True, arrive: float = 0.0,
                  kalman: tuple[float, float] | None = None, model_settings: list[str] = ()) -> Path:
    """Write the run's latest weights (fp16 unless ``half`` is False), its recipe and a card.
    The card also says how the policy is meant to run (:class:`cnstrain.policy.CardSettings`,
    what ``cnstrain eval`` applies unless told otherwise): ``arrive`` (> 0), its arrival
    threshold (``cnstrain val --arrival`` suggests one; also read by
    :meth:`cnstrain.policy.NeuralPolicy.from_checkpoint`), and ``kalman`` (q, r), the loop's
    Kalman smoothing of its command. ``model_settings`` (``KEY=VALUE``) change model config keys
    that leave the weights as they are (:func:`with_model_settings`); the card lists them."""
    import torch

    from cnsdata.config import recipe_hash

    from .checkpoint import model_file
    from .model import load_model
    from .model.serialization import save_model
    from .train import read_metrics

    run, out = Path(run), Path(out)
    weights = model_file(run)
    rj = run / "recipe.json"
    if not rj.is_file():
        raise UserError("not a training run (no recipe.json)", run)
    recipe = json.loads(rj.read_text())
    model = with_model_settings(load_model(weights), list(model_settings), run)
    if half:
        model = model.to(torch.float16)
    out.mkdir(parents=True, exist_ok=True)
    save_model(model, out / "model.safetensors")
    rows = read_metrics(run)
    val = [r for r in rows if "val_loss" in r]
    closed = closed_loop_entries(results)
    card = {
        "name": recipe.get("name"),
        "weights": "model.safetensors",
        "weights_dtype": "float16" if half else "float32",
        "source_run": str(run),
        "source_weights": str(weights),
        "step": max((r["step"] for r in rows), default=0),
        "recipe_hash": recipe_hash(recipe),
        "validation": val[-1] if val else None,
        "data": _data_sources(recipe),
        "stages": _stages(recipe),
        "closed_loop": closed,
    }
    source_card = run / "card.json"
    if not rows and source_card.is_file():
        # an exported policy exported again (other settings): its provenance carries over
        try:
            src = json.loads(source_card.read_text())
        except (OSError, ValueError) as e:
            raise UserError(f"card.json is not readable JSON ({e})", source_card) from None
        card.update(derived_from=str(run), step=src.get("step", 0), source_run=src.get("source_run", str(run)),
                    source_weights=src.get("source_weights", str(weights)))
        if not model_settings:
            card["validation"] = src.get("validation")
        if src.get("model_settings"):
            model_settings = list(src["model_settings"]) + [m for m in model_settings if m not in src["model_settings"]]
    if arrive:
        card["arrive"] = float(arrive)
    if kalman is not None:
        card["kalman"] = {"q": float(kalman[0]), "r": float(kalman[1])}
    if model_settings:
        card["model_settings"] = list(model_settings)
    atomic_write_bytes(out / "recipe.json", (json.dumps(recipe, indent=1, sort_keys=True) + "\n").encode())
    atomic_write_bytes(out / "card.json", (json.dumps(card, indent=1, sort_keys=True) + "\n").encode())
    return out


def configure_parser(p) -> None:
    p.add_argument("run", help="training run directory (its latest complete checkpoint is exported), or an exported "
                        "policy folder (exported again, e.g. with other --model settings; its card's provenance carries over)")
    p.add_argument("--out", required=True, help="folder to write model.safetensors, recipe.json and card.json to")
    p.add_argument("--results", nargs="*", default=[], metavar="DIR", help="cnstrain eval output folders to summarise")
    p.add_argument("--fp32", action="store_true", help="keep fp32 weights (default: fp16, half the size)")
    p.add_argument("--arrive", type=float, default=0.0, metavar="SPEED",
                   help="the policy's arrival threshold, stored in card.json (see cnstrain val --arrival)")
    p.add_argument("--kalman", action="store_true",
                   help="the policy runs with the loop's Kalman smoothing of its command (stored in card.json; "
                        "cnstrain eval applies it unless given --no-kalman)")
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="change a model config key that leaves the weights as they are (e.g. rotation_search=true); "
                        "repeatable, listed in card.json")
    p.add_argument("--kalman-q", type=float, default=1.0, help="with --kalman: its process noise (default 1)")
    p.add_argument("--kalman-r", type=float, default=1e-3, help="with --kalman: its measurement noise (default 1e-3)")


def run(args) -> int:
    if not 0.0 <= args.arrive < 10.0:
        raise UserError(f"--arrive must be in [0, 10), got {args.arrive}")
    if not (args.kalman_q > 0 and args.kalman_r > 0):
        raise UserError(f"--kalman-q and --kalman-r must be positive, got {args.kalman_q} and {args.kalman_r}")
    kalman = (args.kalman_q, args.kalman_r) if args.kalman else None
    out = export_policy(args.run, args.out, args.results, half=not args.fp32, arrive=args.arrive, kalman=kalman,
                        model_settings=args.model)
    print(f"cnstrain export: wrote {out}/model.safetensors, recipe.json and card.json")
    return 0
