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
  arrival threshold (``--arrive``), Kalman smoothing (``--kalman``), when it holds still for
  want of confident matches (``--unsure-confidence``) and how it scales its command near the
  goal (``--adaptive-gain``), which ``cnstrain eval`` applies unless told otherwise.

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
    """The card's ``closed_loop`` rows from ``cnstrain eval`` output directories
    (:func:`cnstrain.evaluate.report.summary_entry`); one without results.json is a UserError
    naming it."""
    from .evaluate.report import read_results, summary_entry

    return [summary_entry(read_results(d)) for d in results]


def _source_card(run: Path) -> dict | None:
    """The card of an exported policy folder being exported again (None for a training run)."""
    p = run / "card.json"
    if (run / "metrics.jsonl").is_file() or not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"card.json is not readable JSON ({e})", p) from None


def chain_entry(chain: str | Path) -> dict:
    """The card's ``chain``: the chain recipe that makes the policy and its steps (kind, recipe,
    output), so the model card can name the data recipes and stages; with each step this
    checkout's chain has finished, the digest of what it made (its record under
    ``runs/chains/NAME``; :mod:`cnstrain.chain.provenance`), so that a reproduction can say where
    it parts (``cnstrain chain RECIPE --compare POLICY``)."""
    from .chain import Chain
    from .chain.runner import Record

    c = Chain(chain)
    steps = []
    for s in c.steps:
        entry = {"step": s.name, "kind": s.kind, "recipe": s.recipe, "out": s.output}
        rec = Record.read(c.record_path(s))
        if rec is not None and rec.status == "done" and rec.output_digest:
            entry["output_digest"] = rec.output_digest
        steps.append(entry)
    return {"recipe": str(chain), "steps": steps}


CLOSED_LOOP_SETTINGS = ("arrive", "unsure", "kalman", "adaptive_gain")
"""The card's keys that change what a policy does in a closed loop (beside its model settings):
an export that changes one of them does not carry its source's closed-loop results over."""


def export_policy(run: str | Path, out: str | Path, results: list[str] = (), half: bool = True, arrive: float = 0.0,
                  unsure: tuple[float, int, int] | None = None, adaptive_gain: tuple[float, ...] | None = None,
                  kalman: tuple[float, float] | None = None, model_settings: list[str] = (), baselines: list[str] = (),
                  about: str = "", limits: list[str] = (), chain: str | Path | None = None) -> Path:
    """Write the run's latest weights (fp16 unless ``half`` is False), its recipe, a card and
    the model card (README.md, :mod:`cnstrain.model_card`).

    The card also says how the policy is meant to run (:class:`cnstrain.policy.CardSettings`,
    what ``cnstrain eval`` applies unless told otherwise): ``arrive`` (> 0), its arrival
    threshold (``cnstrain val --arrival`` suggests one; also read by
    :meth:`cnstrain.policy.NeuralPolicy.from_checkpoint`), ``unsure`` (confidence, steps, after), when
    it holds still for want of confident matches, ``adaptive_gain`` (gain at zero, knee[, least
    confidence]), how it scales its command by its predicted speed (none at gain 1), and ``kalman`` (q, r), the loop's
    Kalman smoothing of its command. ``model_settings`` (``KEY=VALUE``) change model config keys
    that leave the weights as they are (:func:`with_model_settings`); the card lists them.
    ``results`` and ``baselines`` are ``cnstrain eval`` folders of this policy and of what it
    is compared with; ``about``, ``limits`` and ``chain`` (the chain recipe that makes it) are
    the model card's text. Exporting an exported policy folder again carries its provenance
    over, and its text, and its closed-loop rows unless new ones are given or it runs otherwise
    (new model settings, or another of :data:`CLOSED_LOOP_SETTINGS`)."""
    import torch

    from cnsdata.config import recipe_hash

    from .checkpoint import is_checkpoint_name, model_file, step_of
    from .model import load_model
    from .model.serialization import save_model
    from .model_card import model_card
    from .policy import adaptive_gain_values
    from .train import read_metrics

    run, out = Path(run), Path(out)
    weights = model_file(run)
    rj = run / "recipe.json"
    if not rj.is_file():
        raise UserError("not a training run (no recipe.json)", run)
    recipe = json.loads(rj.read_text())
    src = _source_card(run)
    model = with_model_settings(load_model(weights), list(model_settings), run)
    if half:
        model = model.to(torch.float16)
    rows = read_metrics(run) if src is None else []
    # the step of the weights exported: their checkpoint's (a run stopped between checkpoints
    # has logged steps past it), else the last logged one
    step = (step_of(weights.parent) if is_checkpoint_name(weights.parent.name)
            else max((r["step"] for r in rows), default=0))
    val = [r for r in rows if "val_loss" in r and r["step"] <= step]
    card = {
        "name": recipe.get("name"),
        "weights": "model.safetensors",
        "weights_dtype": "float16" if half else "float32",
        "parameters": sum(p.numel() for p in model.parameters()),
        "source_run": str(run),
        "source_weights": str(weights),
        "step": step,
        "recipe_hash": recipe_hash(recipe),
        "validation": val[-1] if val else None,
        "data": _data_sources(recipe),
        "stages": _stages(recipe),
        "closed_loop": closed_loop_entries(results),
        "baselines": closed_loop_entries(baselines),
    }
    if src is not None:  # an exported policy exported again (other settings): its provenance carries over
        new_settings = [m for m in model_settings if m not in src.get("model_settings", [])]
        card.update(step=src.get("step", 0), source_run=src.get("source_run", str(run)),
                    source_weights=src.get("source_weights", str(weights)))
        derived = src.get("derived_from") if run.resolve() == out.resolve() else str(run)  # in place: as it was
        if derived:
            card["derived_from"] = derived
        card.update({k: src[k] for k in ("data", "stages") if k in src})
        if not new_settings:  # the network computes as before: what was measured on val pairs still holds
            card["validation"] = src.get("validation")
            card["baselines"] = card["baselines"] or src.get("baselines", [])
        about, limits = about or src.get("about", ""), list(limits) or src.get("limits", [])
        chain_card = src.get("chain")
        merged = {m.partition("=")[0].strip(): m for m in list(src.get("model_settings", [])) + new_settings}
        model_settings = list(merged.values())  # a key set again replaces its earlier value
    else:
        chain_card = None
    if arrive:
        card["arrive"] = float(arrive)
    if unsure is not None:
        card["unsure"] = {"confidence": float(unsure[0]), "steps": int(unsure[1]), "after": int(unsure[2])}
    if kalman is not None:
        card["kalman"] = {"q": float(kalman[0]), "r": float(kalman[1])}
    gain = None if adaptive_gain is None else adaptive_gain_values(adaptive_gain)
    if gain is not None and gain[0] != 1.0:
        card["adaptive_gain"] = dict(zip(("at_zero", "knee", "confidence"), gain))
    if src is not None and not new_settings and all(card.get(k) == src.get(k) for k in CLOSED_LOOP_SETTINGS):
        card["closed_loop"] = card["closed_loop"] or src.get("closed_loop", [])  # it runs as before
    if model_settings:
        card["model_settings"] = list(model_settings)
    if about:
        card["about"] = about
    if limits:
        card["limits"] = list(limits)
    chain_card = chain_entry(chain) if chain else chain_card
    if chain_card:
        card["chain"] = chain_card
    out.mkdir(parents=True, exist_ok=True)
    save_model(model, out / "model.safetensors")
    atomic_write_bytes(out / "recipe.json", (json.dumps(recipe, indent=1, sort_keys=True) + "\n").encode())
    atomic_write_bytes(out / "card.json", (json.dumps(card, indent=1, sort_keys=True) + "\n").encode())
    atomic_write_bytes(out / "README.md", model_card(card, recipe, str(out)).encode())
    return out


def configure_parser(p) -> None:
    p.add_argument("run", help="training run directory (its latest complete checkpoint is exported), or an exported "
                        "policy folder (exported again, e.g. with other --model settings; its card's provenance carries over)")
    p.add_argument("--out", required=True, help="folder to write model.safetensors, recipe.json and card.json to")
    p.add_argument("--results", nargs="*", default=[], metavar="DIR", help="cnstrain eval output folders to summarise")
    p.add_argument("--fp32", action="store_true", help="keep fp32 weights (default: fp16, half the size)")
    p.add_argument("--arrive", type=float, default=0.0, metavar="SPEED",
                   help="the policy's arrival threshold, stored in card.json (see cnstrain val --arrival)")
    p.add_argument("--unsure-confidence", type=float, default=0.0, metavar="C",
                   help="the policy holds still once its mean match confidence has stayed below C for "
                        "--unsure-steps steps (stored in card.json; 0: never)")
    p.add_argument("--unsure-steps", type=int, default=10, metavar="N", help="with --unsure-confidence (default 10)")
    p.add_argument("--unsure-after", type=int, default=0, metavar="N",
                   help="with --unsure-confidence: the steps are counted from step N of an episode on (default 0)")
    p.add_argument("--adaptive-gain", type=float, nargs="+", default=None, metavar="X",
                   help="AT_ZERO KNEE [CONFIDENCE]: the policy multiplies its command by 1 + (AT_ZERO - 1) "
                        "exp(-speed / KNEE) of its predicted normalised speed (AT_ZERO near the goal, 1 far from it) "
                        "on the steps whose mean match confidence is at least CONFIDENCE (default 0); stored in "
                        "card.json; default none")
    p.add_argument("--kalman", action="store_true",
                   help="the policy runs with the loop's Kalman smoothing of its command (stored in card.json; "
                        "cnstrain eval applies it unless given --no-kalman)")
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="change a model config key that leaves the weights as they are (e.g. rotation_search=true); "
                        "repeatable, listed in card.json")
    p.add_argument("--kalman-q", type=float, default=1.0, help="with --kalman: its process noise (default 1)")
    p.add_argument("--kalman-r", type=float, default=1e-3, help="with --kalman: its measurement noise (default 1e-3)")
    p.add_argument("--baselines", nargs="*", default=[], metavar="DIR",
                   help="cnstrain eval output folders of the baselines, beside the policy's rows in the model card")
    p.add_argument("--about", default="", metavar="TEXT", help="what the policy is, for the model card (README.md)")
    p.add_argument("--limit", action="append", default=[], metavar="TEXT",
                   help="where the policy fails, for the model card; repeatable")
    p.add_argument("--chain", default=None, metavar="RECIPE", help="the chain recipe that makes the policy "
                   "(cnstrain chain adds it), named in the model card with its data recipes and stages")


def run(args) -> int:
    if not 0.0 <= args.arrive < 10.0:
        raise UserError(f"--arrive must be in [0, 10), got {args.arrive}")
    if not (args.kalman_q > 0 and args.kalman_r > 0):
        raise UserError(f"--kalman-q and --kalman-r must be positive, got {args.kalman_q} and {args.kalman_r}")
    if not 0.0 <= args.unsure_confidence < 1.0 or args.unsure_steps < 1 or args.unsure_after < 0:
        raise UserError(f"--unsure-confidence must be in [0, 1), --unsure-steps at least 1 and --unsure-after at least 0, "
                        f"got {args.unsure_confidence}, {args.unsure_steps} and {args.unsure_after}")
    from .policy import adaptive_gain_values

    if args.adaptive_gain is not None:
        try:
            adaptive_gain_values(args.adaptive_gain)
        except ValueError as e:
            raise UserError(f"--adaptive-gain: {e}") from None
    kalman = (args.kalman_q, args.kalman_r) if args.kalman else None
    unsure = (args.unsure_confidence, args.unsure_steps, args.unsure_after) if args.unsure_confidence else None
    out = export_policy(args.run, args.out, args.results, half=not args.fp32, arrive=args.arrive, unsure=unsure,
                        adaptive_gain=args.adaptive_gain, kalman=kalman, model_settings=args.model, baselines=args.baselines, about=args.about,
                        limits=args.limit, chain=args.chain)
    print(f"cnstrain export: wrote {out}/model.safetensors, recipe.json, card.json and README.md")
    return 0
