"""The loss of a recipe, and the validation measurement ``cnstrain fit`` logs and
``cnstrain val`` prints."""

from __future__ import annotations

import torch

from ..losses import (certainty_loss, in_window, match_accuracy, matching_loss, refine_errors, refine_loss, servo_loss,
                      turn_loss, visibility_loss)
from ..recipe import TrainRecipe
from .distributed import autocast_for


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch with its tensors on ``device`` (non-blocking copies)."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def recipe_view(batch: dict, recipe: TrainRecipe) -> dict:
    """The batch as the recipe's network sees it: with ``train.derotate`` each desired camera
    rolled by the quarter turn nearest the pair's in-plane rotation (:func:`turn_desired`)."""
    if not recipe.train.derotate:
        return batch
    from ..model.align import turn_desired, turns_from_labels

    m = recipe.model
    return turn_desired(batch, turns_from_labels(batch["label"]), (m.image_size // m.patch,) * 2)


def recipe_loss(out, batch: dict, recipe: TrainRecipe) -> tuple[torch.Tensor, dict]:
    """The recipe's weighted loss of one batch and its terms (detached floats are the caller's):
    (total, {"loss_norm", "loss_dir"[, "loss_match"][, "loss_refine", "loss_vis"][, "loss_cert"]})."""
    w = recipe.loss
    total, ln, ld = servo_loss(out, batch["label"], w.norm, w.direction)
    terms = {"loss_norm": ln, "loss_dir": ld}
    if out.turn_logits is not None:
        terms["loss_turn"] = turn_loss(out, batch["label"])
        if w.turn > 0:
            total = total + w.turn * terms["loss_turn"]
    if "match_xy" in batch and out.log_scores is not None:
        terms["loss_match"] = matching_loss(out, batch["match_xy"], w.matching_target)
        if out.refined_xy is not None:
            terms["loss_refine"] = refine_loss(out, batch["match_xy"])
            terms["loss_vis"] = visibility_loss(out, batch["match_xy"])
        if out.certainty_logit is not None:
            terms["loss_cert"] = certainty_loss(out, batch["match_xy"])
        for key, weight in (("loss_match", w.matching), ("loss_refine", w.refine), ("loss_vis", w.visibility),
                            ("loss_cert", w.certainty)):
            if key in terms and weight > 0:
                total = total + weight * terms[key]
    return total, terms


@torch.no_grad()
def validation_loss(model, loader_factory, recipe: TrainRecipe, device) -> dict | None:
    """Validation on the first ``val_batches`` batches of the val split: ``val_loss`` (the
    velocity terms with the recipe's weights, comparable across matching weights),
    ``val_loss_norm``, ``val_loss_dir``, and with ground-truth matches ``val_loss_match`` and
    ``val_match_acc`` (share of seen patches matched within one patch); with a refiner also
    ``val_loss_refine``, ``val_loss_vis``, ``val_refine_px`` / ``val_refine_px_median`` (end-point
    error in model pixels of the refined matches in reach) and ``val_vis_acc``, with
    ``model.refine_lk`` ``val_polish_px`` / ``val_polish_px_median`` (the same of the polished ones); with a match
    certainty head ``val_loss_cert`` and ``val_cert_acc`` (its logit's sign against "in reach"); with
    a turn head ``val_loss_turn`` and ``val_turn_acc`` (its chosen quarter turn is the one nearest
    the true in-plane rotation).

    ``loader_factory()`` gives a fresh iterator over val batches, or None without val samples
    (:meth:`~cnstrain.train.streams.Streams.val_iter`); None is returned then, and when the
    iterator is empty. The model is evaluated in eval mode and left in train mode."""
    it = loader_factory()
    if it is None:
        return None
    model.eval()
    sums, n, hits, seen = {}, 0, 0.0, 0
    errors, polished, vis_hits, vis_n, cert_hits = [], [], 0, 0, 0
    turn_hits = turn_n = 0
    w = recipe.loss
    with autocast_for(recipe, device):
        for i, batch in enumerate(it):
            if i >= recipe.train.val_batches:
                break
            b = recipe_view(to_device(batch, device), recipe)
            out = model(b["current"], b["desired"], b.get("match_xy"))
            _total, terms = recipe_loss(out, b, recipe)
            k = b["label"].shape[0]
            row = {"val_loss": w.norm * float(terms["loss_norm"]) + w.direction * float(terms["loss_dir"]),
                   **{"val_" + key: float(v) for key, v in terms.items()}}
            for key, v in row.items():
                sums[key] = sums.get(key, 0.0) + v * k
            n += k
            if out.turn_logits is not None:
                from ..model.align import turns_from_labels

                turn_hits += int((out.turn_logits.argmax(dim=1).cpu() == turns_from_labels(b["label"].cpu())).sum())
                turn_n += k
            if "match_xy" in b:
                acc, m = match_accuracy(out, b["match_xy"])
                if m:
                    hits, seen = hits + acc * m, seen + m
                if out.refined_xy is not None:
                    errors.append(refine_errors(out, b["match_xy"]).cpu())
                    if out.polished_xy is not None:
                        polished.append(refine_errors(out._replace(refined_xy=out.polished_xy), b["match_xy"]).cpu())
                    truth = torch.isfinite(b["match_xy"]).all(dim=-1)
                    vis_hits += int(((out.visibility_logit > 0) == truth).sum())
                    vis_n += truth.numel()
                    if out.certainty_logit is not None:
                        cert_hits += int(((out.certainty_logit > 0) == in_window(out, b["match_xy"])).sum())
    model.train()
    if not n:
        return None
    result = {k: v / n for k, v in sums.items()}
    if seen:
        result["val_match_acc"] = hits / seen
    if errors and sum(e.numel() for e in errors):
        px = torch.cat(errors) * recipe.model.patch
        result["val_refine_px"] = float(px.mean())
        result["val_refine_px_median"] = float(px.median())
    if polished and sum(e.numel() for e in polished):
        px = torch.cat(polished) * recipe.model.patch
        result["val_polish_px"] = float(px.mean())
        result["val_polish_px_median"] = float(px.median())
    if turn_n:
        result["val_turn_acc"] = turn_hits / turn_n
    if vis_n:
        result["val_vis_acc"] = vis_hits / vis_n
        if recipe.model.match_certainty:
            result["val_cert_acc"] = cert_hits / vis_n
    return result
