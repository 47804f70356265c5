"""The training loss (paper, "Supervision"): L1 on the log-norm plus 1 - cos on the direction,
weighted 1 : 1 (the paper gives no weights; both terms are O(1) at the start of training)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .model.matching import bilinear_targets
from .model.network import ServoOutput
from .model.refine import argmax_centres
from .model.velocity import sigma_inv


def servo_loss(pred: ServoOutput, v_target: torch.Tensor, weight_norm: float = 1.0, weight_dir: float = 1.0):
    """(total, loss_norm, loss_dir), batch means, fp32.

    ``v_target`` [B, 6] is the normalised label v* (PBVS in the unit world, canonical camera).
    loss_norm = |sigma^-1(|v*|) - l|; loss_dir = 1 - cos(v*, dir). A zero label has no
    direction: its cosine is taken as 0 (a constant 1 with no gradient), its norm term still
    pulls l to sigma^-1(1e-12).
    """
    with torch.autocast(device_type=v_target.device.type, enabled=False):
        v = v_target.float()
        loss_norm = (sigma_inv(v.norm(dim=-1)) - pred.log_norm.float()).abs().mean()
        loss_dir = (1.0 - F.cosine_similarity(pred.direction.float(), v, dim=-1, eps=1e-12)).mean()
        return weight_norm * loss_norm + weight_dir * loss_dir, loss_norm, loss_dir


def match_targets(match_xy: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(target desired patch index [B, N] (0 where not seen), seen mask [B, N]) from the
    ground-truth landing points ``match_xy`` [B, N, 2] in desired patch units (NaN: not seen)."""
    H16, W16 = grid
    seen = torch.isfinite(match_xy).all(dim=-1)
    xy = torch.nan_to_num(match_xy, nan=0.0).floor().long()
    col, row = xy[..., 0].clamp(0, W16 - 1), xy[..., 1].clamp(0, H16 - 1)
    return torch.where(seen, row * W16 + col, torch.zeros_like(col)), seen


def aligned_truth(pred: ServoOutput, match_xy: torch.Tensor) -> torch.Tensor:
    """The true landing points in the frame S is over: ``match_xy`` itself, or with
    ``model.align_passes`` mapped into the aligned image by the inverse of ``pred.align_map``
    (NaN where that lands outside the image: the patch is not seen there)."""
    if pred.align_map is None:
        return match_xy
    from .model.align import map_points

    H16, W16 = pred.grid
    xy = map_points(torch.linalg.inv(pred.align_map.double()), torch.nan_to_num(match_xy, nan=0.0))
    inside = (torch.isfinite(match_xy).all(dim=-1) & torch.isfinite(xy).all(dim=-1)
              & (xy[..., 0] >= 0) & (xy[..., 0] <= W16) & (xy[..., 1] >= 0) & (xy[..., 1] <= H16))
    return torch.where(inside.unsqueeze(-1), xy, torch.full_like(xy, float("nan")))


def matching_loss(pred: ServoOutput, match_xy: torch.Tensor, target: str = "cell") -> torch.Tensor:
    """Coarse-level match supervision: the mean over seen current patches of the cross-entropy
    of their row of the score matrix against the truth, as detector-free matchers supervise
    their coarse level. ``target="cell"``: -log S[i, t_i], t_i the desired patch holding the
    true landing point; ``"bilinear"``: against :func:`bilinear_targets` (sub-patch position
    kept). With an aligned S the truth is taken in the aligned image (:func:`aligned_truth`).
    fp32; 0 (with a gradient of zeros) when no patch of the batch is seen."""
    match_xy = aligned_truth(pred, match_xy)
    log_S = pred.log_scores if pred.log_scores is not None else pred.scores.clamp_min(1e-30).log()
    with torch.autocast(device_type=match_xy.device.type, enabled=False):
        log_S = log_S.float()
        if target == "cell":
            idx, seen = match_targets(match_xy, pred.grid)
            per_patch = -log_S.gather(-1, idx.unsqueeze(-1)).squeeze(-1)  # [B, N]
        elif target == "bilinear":
            q, seen = bilinear_targets(match_xy, pred.grid)
            per_patch = -(q * log_S).sum(dim=-1)
        else:
            raise ValueError(f"unknown matching target {target!r} (cell or bilinear)")
        w = seen.float()
        return (per_patch * w).sum() / w.sum().clamp_min(1.0)


def in_window(pred: ServoOutput, match_xy: torch.Tensor, radius_patches: float = 1.0) -> torch.Tensor:
    """[B, N] bool: seen patches whose true landing point lies within ``radius_patches`` of
    the coarse match (the centre of the argmax of the learned S, not a teacher's mix) along
    both axes: those the refiner can reach, where its loss and error are taken."""
    S = pred.log_scores if pred.log_scores is not None else pred.scores
    centre = pred.coarse_xy if pred.coarse_xy is not None else argmax_centres(S, pred.grid)
    seen = torch.isfinite(match_xy).all(dim=-1)
    return seen & ((centre - torch.nan_to_num(match_xy, nan=0.0)).abs() <= radius_patches).all(dim=-1)


@torch.no_grad()
def match_accuracy(pred: ServoOutput, match_xy: torch.Tensor) -> tuple[float, int]:
    """(share of seen current patches whose best desired patch (argmax of S) has its centre
    within one patch of the true landing point along both axes, number of seen patches)."""
    n = int(torch.isfinite(match_xy).all(dim=-1).sum())
    return (float(in_window(pred, match_xy).sum()) / n if n else float("nan")), n


def refine_loss(pred: ServoOutput, match_xy: torch.Tensor) -> torch.Tensor:
    """Mean end-point error (Euclidean, desired patch units) of the refined matches over the
    patches in reach (:func:`in_window`); 0 with a zero gradient when none is."""
    with torch.autocast(device_type=match_xy.device.type, enabled=False):
        ok = in_window(pred, match_xy)
        err = (pred.refined_xy.float() - torch.nan_to_num(match_xy.float(), nan=0.0)).norm(dim=-1)
        w = ok.float()
        return (err * w).sum() / w.sum().clamp_min(1.0)


def visibility_loss(pred: ServoOutput, match_xy: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the visibility logits against "seen in the desired image"
    (inside it and not occluded: a finite ground-truth match), over every current patch."""
    seen = torch.isfinite(match_xy).all(dim=-1).float()
    return F.binary_cross_entropy_with_logits(pred.visibility_logit.float(), seen)


def certainty_loss(pred: ServoOutput, match_xy: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the match-certainty logits against "in the refiner's reach"
    (:func:`in_window`: seen, and the coarse match within one patch of the truth), over every
    current patch."""
    return F.binary_cross_entropy_with_logits(pred.certainty_logit.float(), in_window(pred, match_xy).float())


@torch.no_grad()
def refine_errors(pred: ServoOutput, match_xy: torch.Tensor) -> torch.Tensor:
    """End-point errors (desired patch units) of the refined matches at the patches in reach, 1-D."""
    ok = in_window(pred, match_xy)
    return (pred.refined_xy.float() - torch.nan_to_num(match_xy.float(), nan=0.0)).norm(dim=-1)[ok]


def turn_loss(pred: ServoOutput, label: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the learned quarter-turn scores ``pred.turn_logits`` [B, 4] against the
    soft targets of the pairs' true in-plane rotations (:func:`cnstrain.model.align.turn_targets`),
    batch mean, fp32."""
    from .model.align import turn_targets

    with torch.autocast(device_type=label.device.type, enabled=False):
        q = turn_targets(label.float()).to(pred.turn_logits.device)
        return -(q * torch.log_softmax(pred.turn_logits.float(), dim=-1)).sum(dim=-1).mean()
