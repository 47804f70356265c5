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

from cnsdata.config import add_set_argument
from cnsdata.errors import UserError

from .checkpoint import model_file
from .model import load_model
from .recipe import load_train_recipe
from .train import Streams, validation_loss
from .train.validation import recipe_view


def load_with_settings(path, settings: list[str] = ()):
    """The weights at ``path`` with ``--model`` settings applied (:func:`cnstrain.export.with_model_settings`)."""
    from .export import with_model_settings

    return with_model_settings(load_model(path), list(settings), path)


def val_losses(recipe_path: str, weights: list[str], overrides: list[str] = (), settings: list[str] = ()) -> list[dict]:
    recipe = load_train_recipe(recipe_path, list(overrides))
    paths = [model_file(w) for w in weights]  # a wrong path fails before any data is read
    streams = Streams(recipe, 0, 1)
    out = []
    for path in paths:
        model = load_with_settings(path, settings)
        if model.config.image_size != recipe.model.image_size:
            raise UserError(f"weights are for {model.config.image_size} px images, the recipe's model for {recipe.model.image_size}", path)
        v = validation_loss(model, streams.val_iter, recipe, torch.device("cpu"))
        if v is None:
            raise UserError("the recipe's data sources have no val samples", recipe_path)
        out.append({"weights": str(path), **v})
    return out


ARRIVE_GRID = (0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15)
"""Candidate arrival thresholds (normalised speed) that ``--arrival`` scores."""
ARRIVE_PRECISION = 0.95
"""The suggested threshold is the largest candidate whose stops are inside the tolerance this often."""


@torch.no_grad()
def arrival_table(model, recipe, translation: float | None = None, rotation_deg: float | None = None) -> dict:
    """How well the predicted normalised speed sigma(l) tells "arrived": on the validation
    batches, for each threshold of ARRIVE_GRID, the share of pairs predicted below it, the
    precision (share of those inside the success tolerance: |nu*| < ``translation``, the
    translation error over d*, and |omega*| < ``rotation_deg``, from the label) and the recall
    (share of pairs inside the tolerance predicted below it); ``suggested``: the largest
    threshold with precision >= ARRIVE_PRECISION and at least one pair below it (0: none), the
    value for ``cnstrain eval --arrive`` / ``cnstrain export --arrive``. The tolerance defaults
    to the closed-loop benchmark's (:class:`cnstrain.evaluate.bench.LoopConfig`)."""
    import numpy as np

    from .evaluate.bench import LoopConfig

    loop = LoopConfig()
    translation = loop.success_translation if translation is None else translation
    rotation_deg = loop.success_rotation_deg if rotation_deg is None else rotation_deg

    it = Streams(recipe, 0, 1).val_iter()
    if it is None:
        raise UserError("the recipe's data sources have no val samples")
    model.eval()
    speeds, labels = [], []
    for i, b in enumerate(it):
        if i >= recipe.train.val_batches:
            break
        speeds.append(model(b["current"], b["desired"], b.get("match_xy")).velocity().norm(dim=-1).double().numpy())
        labels.append(b["label"].double().numpy())
    s, v = np.concatenate(speeds), np.concatenate(labels)
    inside = (np.linalg.norm(v[:, :3], axis=1) < translation) & (np.linalg.norm(v[:, 3:], axis=1) < np.deg2rad(rotation_deg))
    rows, suggested = [], 0.0
    for tau in ARRIVE_GRID:
        below = s < tau
        precision = float(inside[below].mean()) if below.any() else float("nan")
        recall = float(below[inside].mean()) if inside.any() else float("nan")
        rows.append({"arrive": tau, "below": float(below.mean()), "precision": precision, "recall": recall})
        if below.any() and precision >= ARRIVE_PRECISION:
            suggested = tau
    return {"pairs": int(len(s)), "inside": float(inside.mean()), "thresholds": rows, "suggested": suggested}


def constant_baseline(recipe) -> dict:
    """The best constant prediction and its validation terms, on the batches ``val`` reads.

    The constant is fitted on the *train* split of the recipe's sources (weighted as the
    recipe weights them): the median log-norm of the labels (the L1 optimum) and their mean unit
    direction (the optimum of the mean cosine). Any policy whose ``val_loss_dir`` is not below
    this one's has learnt nothing about the direction of motion."""
    import numpy as np

    from cnsdata.dataset.manifest import read_manifest, shard_file
    from cnsdata.geometry import sigma_inv
    from cnsdata.storage import open_root, parse_storage_options

    from .data.mcap_read import read_pairs

    log_norms, dirs, weights = [], [], []
    options = parse_storage_options(recipe.data.storage_options)
    for src in recipe.data.sources:
        labels = []
        root = open_root(src.path, options)
        for entry in read_manifest(root).shards:
            found, _ = read_pairs(shard_file(root, entry), images=False, validate_crcs=False)
            labels += [rec["label"] for rec, _p in found.values() if rec["split"] == "train"]
        if not labels:
            continue
        v = np.asarray(labels, dtype=np.float64)
        n = np.linalg.norm(v, axis=1)
        keep = n > 0
        log_norms.append(sigma_inv(n[keep]))
        dirs.append(v[keep] / n[keep, None])
        weights.append(np.full(int(keep.sum()), src.weight / max(1, int(keep.sum()))))
    if not dirs:
        raise UserError("the recipe's data sources have no train samples to fit a constant to")
    ln, d, w = np.concatenate(log_norms), np.concatenate(dirs), np.concatenate(weights)
    order = np.argsort(ln)
    cum = np.cumsum(w[order])
    l_const = float(ln[order][np.searchsorted(cum, cum[-1] / 2)])
    mean_dir = (d * w[:, None]).sum(axis=0)
    mean_dir /= np.linalg.norm(mean_dir)
    streams = Streams(recipe, 0, 1)
    it = streams.val_iter()
    if it is None:
        raise UserError("the recipe's data sources have no val samples")
    sums, count = np.zeros(2), 0
    for i, batch in enumerate(it):
        if i >= recipe.train.val_batches:
            break
        v = batch["label"].double().numpy()
        n = np.linalg.norm(v, axis=1)
        cos = np.where(n > 0, v @ mean_dir / np.maximum(n, 1e-300), 0.0)
        sums += [np.abs(sigma_inv(np.maximum(n, 1e-12)) - l_const).sum(), (1.0 - cos).sum()]
        count += len(v)
    w_ = recipe.loss
    return {"weights": "constant", "val_loss": float(w_.norm * sums[0] / count + w_.direction * sums[1] / count),
            "val_loss_norm": float(sums[0] / count), "val_loss_dir": float(sums[1] / count),
            "log_norm": l_const, "direction": [float(x) for x in mean_dir]}


MATCH_TAIL_PX = 6.0
"""``--match-oracle``: a refined match in the refiner's reach is in the tail beyond this many
pixels (at the network's resolution) of the truth."""


@torch.no_grad()
def match_oracle_table(model, recipe) -> dict:
    """What limits a refined-match policy's direction term: on the validation batches, the
    trained controller (:meth:`cnstrain.model.CNSNet.control`) fed the network's own refined
    matches with classes of them swapped for the exact ones (where seen): the coarse misses
    (seen patches whose coarse match is out of the refiner's reach), the refiner's tail (in
    reach, more than MATCH_TAIL_PX pixels off), both, every seen one; the weights stay the
    network's own unless said. Also the shares of those classes, the refined matches' median
    error in reach, and the weight the network gives unseen patches. A class whose swap brings
    the direction term down most is where the matches fall short."""
    import torch.nn.functional as F

    from .losses import in_window

    if not model.config.refine:
        raise UserError("--match-oracle needs a model with refined matches (model.refine = true)")
    it = Streams(recipe, 0, 1).val_iter()
    if it is None:
        raise UserError("the recipe's data sources have no val samples")
    patch = model.config.patch
    names = ("own", "coarse misses exact", "refiner tail exact", "both exact", "every seen match exact",
             "every seen match exact, weight 1 where seen, 0 elsewhere")
    sums, pairs = dict.fromkeys(names, 0.0), 0
    counts = dict(seen=0, out_of_reach=0, in_reach=0, tail=0, unseen=0)
    unseen_weight, errors = 0.0, []
    for i, b in enumerate(it):
        if i >= recipe.train.val_batches:
            break
        cur, des, truth, label = b["current"], b["desired"], b["match_xy"], b["label"].float()
        out = model(cur, des, truth)
        seen = torch.isfinite(truth).all(dim=-1)
        reach = in_window(out, truth)
        own = out.read_xy  # what the controller reads
        err = (own - torch.nan_to_num(truth)).norm(dim=-1) * patch
        tail = reach & (err > MATCH_TAIL_PX)
        miss = seen & ~reach
        logit = out.certainty_logit if out.certainty_logit is not None else out.visibility_logit
        w = torch.sigmoid(logit)
        exact = torch.where(seen.unsqueeze(-1), torch.nan_to_num(truth), own)
        swap = lambda mask: torch.where(mask.unsqueeze(-1), exact, own)  # noqa: E731
        for name, (xy, weight) in zip(names, ((own, w), (swap(miss), w), (swap(tail), w), (swap(miss | tail), w),
                                              (exact, w), (exact, seen.float()))):
            _, direction = model.control(cur, des, xy, weight)
            sums[name] += float((1.0 - F.cosine_similarity(direction.float(), label, dim=-1, eps=1e-12)).sum())
        pairs += len(label)
        counts["seen"] += int(seen.sum())
        counts["out_of_reach"] += int(miss.sum())
        counts["in_reach"] += int(reach.sum())
        counts["tail"] += int(tail.sum())
        counts["unseen"] += int((~seen).sum())
        unseen_weight += float(w[~seen].sum())
        errors.append(err[reach])
    if pairs == 0:
        raise UserError("the recipe's data sources have no val samples")
    e = torch.cat(errors)
    return {"pairs": pairs, "direction": {k: v / pairs for k, v in sums.items()},
            "out_of_reach_share_of_seen": counts["out_of_reach"] / max(1, counts["seen"]),
            "tail_share_of_in_reach": counts["tail"] / max(1, counts["in_reach"]),
            "refined_px_median_in_reach": float(e.median()) if e.numel() else float("nan"),
            "mean_weight_unseen": unseen_weight / max(1, counts["unseen"]), "tail_px": MATCH_TAIL_PX}


ROLL_BINS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0)
"""``--bins``: edges of the |in-plane rotation| bins (degrees)."""
TILT_BINS_DEG = (0.0, 15.0, 30.0, 45.0, 60.0, 180.0)
"""``--bins``: edges of the tilt bins (angle between the optical axes, degrees)."""


class SceneTraits:
    """The scene traits (:func:`cnstrain.evaluate.metrics.scene_traits`) of a recipe's samples,
    read from the scene specs their shards carry as attachments: a sample (data source index,
    dataset index, scene id) asks the shard that holds it, which is read once (its summary and
    attachments; a shard in object storage through the loader's shard cache,
    :func:`cnsdata.dataset.manifest.shard_file`)."""

    def __init__(self, recipe):
        from cnsdata.objectcache import ObjectCache
        from cnsdata.storage import parse_storage_options

        from .data import LoaderConfig

        loader = LoaderConfig.from_recipe(recipe)
        self.sources = [s.path for s in recipe.data.sources]
        self.options = parse_storage_options(recipe.data.storage_options)
        self.cache = ObjectCache(loader.cache_dir, loader.cache_bytes)
        self._shards: dict[int, tuple] = {}  # source -> (root, first indices, entries)
        self._read: dict[tuple[int, str], dict[str, dict]] = {}  # (source, shard name) -> traits by scene id

    def __call__(self, source: int, index: int, scene_id: str) -> dict | None:
        import bisect

        from cnsdata.dataset.manifest import read_manifest, shard_file
        from cnsdata.dataset.shards import read_shard_info
        from cnsdata.sim.scene import SceneSpec
        from cnsdata.storage import open_root

        from .evaluate.metrics import scene_traits

        if source not in self._shards:
            root = open_root(self.sources[source], self.options)
            entries = sorted(read_manifest(root).shards, key=lambda e: e.first_index)
            self._shards[source] = (root, [e.first_index for e in entries], entries)
        root, firsts, entries = self._shards[source]
        k = bisect.bisect_right(firsts, index) - 1
        if k < 0 or index >= entries[k].first_index + entries[k].samples:
            return None
        key = (source, entries[k].name)
        if key not in self._read:
            scenes = read_shard_info(shard_file(root, entries[k], self.cache)).scenes
            self._read[key] = {sid: scene_traits(SceneSpec.from_dict(spec)) for sid, spec in scenes.items()}
        return self._read[key].get(scene_id)


@torch.no_grad()
def binned_table(model, recipe) -> dict:
    """Where matching breaks: on the validation batches, coarse match accuracy (the share of
    seen patches whose argmax lies within one patch of the truth, pooled over the bin's pairs)
    and the direction term, binned by the pair's relative in-plane rotation and by its tilt
    (:func:`cnsdata.geometry.roll_and_tilt` of the relative pose, which the label's inverse PBVS
    gives back exactly), and grouped by the scene's ground texture and its number of objects
    (:class:`SceneTraits`). -> {"pairs", "roll": [rows], "tilt": [rows], "ground": [rows],
    "objects": [rows]}, a row per bin: {"lo", "hi", "pairs", "match_acc", "dir"} ("name"
    instead of "lo" and "hi" for the scene rows)."""
    import numpy as np
    import torch.nn.functional as F

    from cnsdata.geometry import inverse_pbvs, roll_and_tilt

    from .losses import in_window

    it = Streams(recipe, 0, 1).val_iter()
    if it is None:
        raise UserError("the recipe's data sources have no val samples")
    from .evaluate.metrics import OBJECT_BIN_LABELS, ground_order, object_bin

    model.eval()
    traits_of = SceneTraits(recipe)
    rolls, tilts, dirs, hits, seens, grounds, objects = [], [], [], [], [], [], []
    for i, b in enumerate(it):
        if i >= recipe.train.val_batches:
            break
        b = recipe_view(b, recipe)
        truth = b.get("match_xy")
        out = model(b["current"], b["desired"], truth)
        label = b["label"].float()
        dirs.append((1.0 - F.cosine_similarity(out.direction.float(), label, dim=-1, eps=1e-12)).numpy())
        if truth is not None:
            seen = torch.isfinite(truth).all(dim=-1)
            hits.append(in_window(out, truth).sum(dim=-1).numpy())
            seens.append(seen.sum(dim=-1).numpy())
        for v in b["label"].double().numpy():
            roll, tilt = roll_and_tilt(inverse_pbvs(v)[:3, :3])
            rolls.append(abs(roll))
            tilts.append(tilt)
        for source, index, scene_id in zip(b["source"].tolist(), b["index"].tolist(), b["scene_id"]):
            t = traits_of(source, index, scene_id) or {"ground": "unknown", "objects": 0}
            grounds.append(t["ground"])
            objects.append(t["objects"])
    if not dirs:
        raise UserError("the recipe's data sources have no val samples")
    d = np.concatenate(dirs)
    h = np.concatenate(hits) if hits else None
    n = np.concatenate(seens) if seens else None

    def row(m, **where):
        acc = float(h[m].sum() / n[m].sum()) if h is not None and n[m].sum() else float("nan")
        return {**where, "pairs": int(m.sum()), "match_acc": acc, "dir": float(d[m].mean()) if m.any() else float("nan")}

    def rows(values, edges):
        values = np.asarray(values)
        out = []
        for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            last = k == len(edges) - 2
            out.append(row((values >= lo) & ((values <= hi) if last else (values < hi)), lo=lo, hi=hi))
        return out

    g, o = np.asarray(grounds), np.asarray([object_bin(n) for n in objects])
    return {"pairs": int(len(d)), "roll": rows(rolls, ROLL_BINS_DEG), "tilt": rows(tilts, TILT_BINS_DEG),
            "ground": [row(g == k, name=k) for k in ground_order(grounds)],
            "objects": [row(o == b, name=b) for b in OBJECT_BIN_LABELS]}


def configure_parser(p) -> None:
    p.add_argument("recipe", help="training recipe whose data and validation settings to use")
    p.add_argument("weights", nargs="*", help="run directory, checkpoint folder or model.safetensors")
    p.add_argument("--constant", action="store_true",
                   help="also score the best constant prediction (fitted on the train split) on the same batches")
    add_set_argument(p)
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="change a model config key that leaves the weights as they are, for every weights "
                        "(e.g. rotation_search=true; repeatable)")
    p.add_argument("--arrival", action="store_true",
                   help="also score the predicted speed as an arrival test (precision and recall of "
                        "'below a threshold' against the success tolerance) and suggest --arrive")
    p.add_argument("--match-oracle", action="store_true",
                   help="refined-match policies: the direction term with classes of the refined matches "
                        "swapped for the exact ones (what limits it)")
    p.add_argument("--bins", action="store_true",
                   help="also the coarse match accuracy and the direction term binned by the pairs' in-plane "
                        "rotation and tilt, and by the scene's ground texture and objects (where matching breaks)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


def run(args) -> int:
    if not args.weights and not args.constant:
        raise UserError("name at least one set of weights, or --constant")
    rows = val_losses(args.recipe, args.weights, args.set, args.model) if args.weights else []
    if args.arrival:
        recipe = load_train_recipe(args.recipe, list(args.set))
        for row in rows:
            row["arrival"] = arrival_table(load_with_settings(row["weights"], args.model), recipe)
    if args.match_oracle:
        recipe = load_train_recipe(args.recipe, list(args.set))
        for row in rows:
            row["match_oracle"] = match_oracle_table(load_with_settings(row["weights"], args.model), recipe)
    if args.bins:
        recipe = load_train_recipe(args.recipe, list(args.set))
        for row in rows:
            row["bins"] = binned_table(load_with_settings(row["weights"], args.model), recipe)
    if args.constant:
        rows.append(constant_baseline(load_train_recipe(args.recipe, list(args.set))))
    for row in rows:
        if args.json:
            print(json.dumps(row))
        else:
            extra = f", match accuracy {row['val_match_acc']:.3f}" if "val_match_acc" in row else ""
            print(f"{row['weights']}: val_loss {row['val_loss']:.4f} (norm {row['val_loss_norm']:.4f}, "
                  f"dir {row['val_loss_dir']:.4f}{extra})")
            if "arrival" in row:
                a = row["arrival"]
                print(f"  arrival on {a['pairs']} pairs ({a['inside']:.3f} inside the tolerance):")
                for t in a["thresholds"]:
                    print(f"    speed < {t['arrive']:<5g} {t['below']:.3f} of pairs, precision {t['precision']:.3f}, recall {t['recall']:.3f}")
                print(f"  suggested --arrive {a['suggested']:g}")
            if "bins" in row:
                t = row["bins"]
                for key, title in (("roll", "|in-plane rotation|"), ("tilt", "tilt")):
                    print(f"  by {title} ({t['pairs']} pairs):")
                    for r in t[key]:
                        print(f"    {r['lo']:5.0f}-{r['hi']:<5.0f} deg  {r['pairs']:4d} pairs  match accuracy "
                              f"{r['match_acc']:.3f}  dir {r['dir']:.4f}")
                for key, title in (("ground", "ground texture"), ("objects", "objects in the scene")):
                    print(f"  by {title}:")
                    for r in t[key]:
                        print(f"    {r['name']:>11}  {r['pairs']:4d} pairs  match accuracy {r['match_acc']:.3f}  dir {r['dir']:.4f}")
            if "match_oracle" in row:
                m = row["match_oracle"]
                print(f"  match oracle on {m['pairs']} pairs: out of reach {m['out_of_reach_share_of_seen']:.3f} of seen, "
                      f"tail (> {m['tail_px']:g} px) {m['tail_share_of_in_reach']:.3f} of in reach, median error in reach "
                      f"{m['refined_px_median_in_reach']:.2f} px, mean weight on unseen patches {m['mean_weight_unseen']:.2f}")
                for name, value in m["direction"].items():
                    print(f"    dir {value:.4f}  {name}")
    return 0
