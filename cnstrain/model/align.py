"""Wide viewpoint changes: the coarse matching redone on the desired image aligned to the current one.

A matcher trained on near poses finds the right patch for 0.86-0.90 of the patches while the
in-plane rotation between the two images stays within about 45 degrees, and for 0.03-0.08 beyond
90 (docs/results.md). The scenes are a textured ground plane with objects on it, so one global
map (a similarity, then a homography) carries most of the way from one view to the other: fit
it robustly (RANSAC) to the coarse matches, even when only a third of them are right, warp the
desired image by it into the current image's frame, and match again. The second matching sees
a near pair; its matches are mapped back into the desired image's own coordinates.

Coordinates are patch units of the network's grid (the image spans [0, W16] x [0, H16], pixel
centres at half-pixels, as the ground-truth matches); a map ``H`` [3, 3] sends a point of the
aligned image (which is in the current image's frame) to the desired image: the aligned image is
``A(p) = desired(H p)``.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import torch
import torch.nn.functional as F

ALIGN_KINDS = ("similarity", "homography")
"""The global maps an alignment pass may fit, in order: the first pass fits a similarity (two
points a sample: robust when few coarse matches are right), later ones a homography."""


def turn_map(k: int, grid: tuple[int, int]) -> torch.Tensor:
    """[3, 3] the map H of ``torch.rot90(desired, k, dims=(-2, -1))``: that image at p is the
    desired one at H p (a square grid of side n; patch units). rot90 by one turn sends array
    row r, column c to row n - 1 - c, column r, so its point (x, y) shows desired (n - y, x)."""
    n = float(grid[0])
    if grid[0] != grid[1]:
        raise ValueError(f"a quarter turn needs a square patch grid, got {grid[0]} x {grid[1]}")
    one = torch.tensor([[0.0, -1.0, n], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    H = torch.eye(3, dtype=torch.float64)
    for _ in range(k % 4):
        H = H @ one
    return H


def map_points(H: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Points ``xy`` [B, N, 2] mapped by per-pair maps ``H`` [B, 3, 3] (float32 out; a point
    sent to infinity becomes NaN)."""
    H = H.to(xy.device, torch.float64)
    p = torch.cat([xy.double(), torch.ones_like(xy[..., :1], dtype=torch.float64)], dim=-1) @ H.transpose(1, 2)
    z = p[..., 2:3]
    out = p[..., :2] / torch.where(z.abs() > 1e-12, z, torch.full_like(z, float("nan")))
    return out.float()


def warp_to_current(img: torch.Tensor, H: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """The aligned image A(p) = img(H p): ``img`` [B, 3, Hpx, Wpx] (float, any normalisation),
    ``H`` [B, 3, 3] in patch units; bilinear, zeros outside ``img``. -> [B, 3, Hpx, Wpx]."""
    B, _, Hp, Wp = img.shape
    q = map_points(H, _pixel_centres(Hp, Wp, grid[0], grid[1]).expand(B, -1, -1)).double()  # desired patch units
    q = torch.nan_to_num(q, nan=-1e6)
    g = torch.stack([2 * q[..., 0] / grid[1] - 1, 2 * q[..., 1] / grid[0] - 1], dim=-1)
    return F.grid_sample(img.float(), g.view(B, Hp, Wp, 2).to(img.device, torch.float32), mode="bilinear",
                         padding_mode="zeros", align_corners=False)


@lru_cache(maxsize=16)
def _pixel_centres(Hp: int, Wp: int, h16: int, w16: int) -> torch.Tensor:
    """[1, Hp * Wp, 2] fp32 the pixel centres (x, y) of an Hp x Wp image in patch units of an
    h16 x w16 grid, row-major: computed once per size (read-only; every aligning step warps)."""
    with torch.no_grad(), torch.inference_mode(False):
        ys = (torch.arange(Hp, dtype=torch.float64) + 0.5) * h16 / Hp
        xs = (torch.arange(Wp, dtype=torch.float64) + 0.5) * w16 / Wp
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], dim=-1).view(1, Hp * Wp, 2).float()


def robust_map(src: np.ndarray, dst: np.ndarray, kind: str, threshold: float) -> tuple[np.ndarray | None, int]:
    """RANSAC fit of ``dst ~ H src`` (points [N, 2], patch units; NaN rows left out) with OpenCV
    (a deterministic sampler): ``kind`` "similarity" (rotation, zoom, translation) or
    "homography"; ``threshold`` the inlier distance in patch units. -> (H [3, 3] or None when
    there are too few points or no fit, number of inliers)."""
    ok = np.isfinite(dst).all(axis=1) & np.isfinite(src).all(axis=1)
    s, d = src[ok].astype(np.float32), dst[ok].astype(np.float32)
    need = 2 if kind == "similarity" else 4
    if len(s) < need + 1:
        return None, 0
    if kind == "similarity":
        M, inliers = cv2.estimateAffinePartial2D(s, d, method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                                 maxIters=2000, confidence=0.999, refineIters=10)
        H = None if M is None else np.vstack([M.astype(np.float64), [0.0, 0.0, 1.0]])
    elif kind == "homography":
        H, inliers = cv2.findHomography(s, d, cv2.RANSAC, threshold, maxIters=2000, confidence=0.999)
    else:
        raise ValueError(f"unknown alignment kind {kind!r} (one of {ALIGN_KINDS})")
    if H is None or inliers is None or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-6:
        return None, 0
    return H.astype(np.float64), int(inliers.sum())


def corner_shift(H: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[B] how far maps ``H`` [B, 3, 3] move the image's corners, at most (patch units; inf
    where a corner goes to infinity): 0 for the identity."""
    corners = torch.tensor([[0.0, 0.0], [grid[1], 0.0], [0.0, grid[0]], [grid[1], grid[0]]])
    moved = map_points(H, corners.expand(len(H), -1, -1))
    shift = (moved - corners).abs().amax(dim=(1, 2))
    return torch.nan_to_num(shift, nan=float("inf"))


def rotation_of(H: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[B] the in-plane rotation (radians, (-pi, pi]) of maps ``H`` [B, 3, 3] at the image
    centre: the rotation part of their Jacobian there (the angle of :func:`turn_map` of k is
    k pi / 2)."""
    H = H.double()
    c = torch.tensor([grid[1] / 2.0, grid[0] / 2.0, 1.0], dtype=torch.float64)
    q = H @ c  # [B, 3]
    w = q[:, 2:3]
    J = (H[:, :2, :2] - q[:, :2, None] * H[:, 2:3, :2] / w[..., None]) / w[..., None]  # d(Hp)/dp at c
    return torch.atan2(J[:, 1, 0] - J[:, 0, 1], J[:, 0, 0] + J[:, 1, 1])


def turn_of(H: torch.Tensor, grid: tuple[int, int], hysteresis_deg: float = 45.0) -> torch.Tensor:
    """[B] the quarter turn (0-3) nearest to the in-plane rotation of maps ``H`` [B, 3, 3] at
    the image centre (:func:`rotation_of`); with ``hysteresis_deg`` above 45, a rotation within
    that many degrees of no turn is no turn (a closed loop that tracks the turn then does not
    flip between two neighbours while the rotation sits near 45 degrees)."""
    angle = rotation_of(H, grid)
    k = torch.remainder(torch.round(angle / (torch.pi / 2)), 4).long()
    return torch.where(angle.abs() <= np.radians(hysteresis_deg), torch.zeros_like(k), k)


TURN_SIGMA_DEG = 30.0
"""Width of the soft quarter-turn targets (:func:`turn_targets`), degrees."""


def label_roll(label: torch.Tensor) -> torch.Tensor:
    """[B] the in-plane rotation (radians, in (-pi, pi]) of the relative pose behind normalised
    PBVS labels ``label`` [B, 6] (omega = -theta u, gain 1: the rotation vector is -omega): the
    twist about the optical axis of the swing-twist split (cnsdata.geometry.roll_and_tilt)."""
    w = -label[:, 3:].double()
    theta = w.norm(dim=-1)
    half = theta / 2
    k = torch.where(theta > 1e-12, torch.sin(half) / theta.clamp_min(1e-12), torch.full_like(theta, 0.5))
    qz, qw = k * w[:, 2], torch.cos(half)
    roll = 2 * torch.atan2(qz, qw)
    return torch.remainder(roll + torch.pi, 2 * torch.pi) - torch.pi


def turns_from_labels(label: torch.Tensor) -> torch.Tensor:
    """[B] the quarter turn of the desired image that best undoes each pair's in-plane rotation
    (the k whose :func:`turn_map` is nearest the relative roll): what the turn head learns."""
    return torch.remainder(torch.round(label_roll(label) / (torch.pi / 2)), 4).long()


def turn_targets(label: torch.Tensor, sigma_deg: float = TURN_SIGMA_DEG) -> torch.Tensor:
    """[B, 4] soft targets over the quarter turns: a wrapped Gaussian in the angle between each
    turn and the pair's roll (a pair rolled by 45 deg is as well served by two turns)."""
    roll = label_roll(label)[:, None]
    k = torch.arange(4, dtype=torch.float64, device=label.device)[None] * (torch.pi / 2)
    d = torch.remainder(roll - k + torch.pi, 2 * torch.pi) - torch.pi
    logits = -0.5 * (d / torch.deg2rad(torch.tensor(sigma_deg, dtype=torch.float64))) ** 2
    return torch.softmax(logits, dim=-1).float()


def unturn_velocity(v: np.ndarray, k: int) -> np.ndarray:
    """The PBVS velocity (6,) that brings the current camera to the desired one, from ``v``,
    the one towards the virtual desired camera whose image is the desired one turned by k
    quarter turns (``torch.rot90(desired, k)``: that camera rolled by 90k degrees about its
    optical axis, T_des Rz(90 k)). Exact in the pose: the relative pose behind ``v`` (inverse
    PBVS, gain 1) seen from the real desired camera, PBVS again."""
    from cnsdata.geometry import inverse_pbvs, make_pose, pbvs_velocity

    return pbvs_velocity(_roll(k) @ inverse_pbvs(np.asarray(v, np.float64)))


def _roll(k: int) -> np.ndarray:
    """[4, 4] the camera roll Rz(90 k) about the optical axis."""
    from cnsdata.geometry import make_pose

    a = np.pi / 2 * (k % 4)
    return make_pose(np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))


def turn_desired(batch: dict, k: torch.Tensor, grid: tuple[int, int]) -> dict:
    """A batch whose desired cameras are rolled by k quarter turns about their optical axes
    (``k`` [B] integers): exact new pairs, no rendering. The desired image is turned
    (``torch.rot90(desired, k)``: a square image with the principal point at its centre is
    permuted, not resampled), the label is the PBVS towards the rolled camera (the inverse of
    :func:`unturn_velocity`), and the ground-truth landing points move with the desired image
    (:func:`turn_map`). The current image, its patches and K are unchanged: the current view
    keeps the upright orientation every training pair has (the camera's image "down" along the
    meridian, so the far side of a tilted view at the top)."""
    out = dict(batch)
    ks = [int(v) % 4 for v in k.tolist()]
    if not any(ks):
        return out
    from cnsdata.geometry import inverse_pbvs, pbvs_velocity

    out["desired"] = torch.stack([torch.rot90(d, kk, dims=(-2, -1)) if kk else d for d, kk in zip(batch["desired"], ks)])
    label = batch["label"]
    out["label"] = torch.stack([
        torch.from_numpy(pbvs_velocity(np.linalg.inv(_roll(kk)) @ inverse_pbvs(l.double().numpy()))).to(l.dtype) if kk else l
        for l, kk in zip(label.cpu(), ks)]).to(label.device)
    if batch.get("match_xy") is not None:
        xy = batch["match_xy"]
        inv = torch.stack([torch.linalg.inv(turn_map(kk, grid)) for kk in ks]).float()
        out["match_xy"] = map_points(inv.to(xy.device), xy)  # NaN (not seen) stays NaN
    return out
