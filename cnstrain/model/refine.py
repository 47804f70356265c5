"""Sub-patch refinement of the coarse matches.

The score matrix places each current patch's match on the 16-pixel patch grid; the controller
needs more (docs/notebook.md: on exact matches it servoes 20/20, on the nearest patch centre
6/20). The refiner looks again at the pixels: for current patch i it cuts a crop of the current
image around the patch centre and one of the desired image around the coarse match c_i (the
expectation of S over the 3 x 3 patches around its argmax), stacks them (early fusion, as
patch-alignment networks do) and regresses the offset d_i from c_i to the true landing point:

    refined x_i = c_i + d_i(crop_cur(i), crop_des(c_i))       (desired patch units)

Positions are in desired patch units, as the ground truth ``match_xy``
(cnsdata.geometry.correspondence), and the refined matches feed the controller as the bilinear
score matrix a perfect matcher would give (matching.true_score_matrix), each row weighted by the
predicted visibility of its patch. (A first design correlated stride-4 features in a one-patch
window, LoFTR's fine level: after 600 steps its error was no lower than the 3 x 3 expectation's.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .fine import _conv
from .rope import patch_positions


class FineMatcher(nn.Module):
    """Regresses the sub-patch offset of each coarse match from two ``crop`` x ``crop`` pixel
    crops (current around the patch centre, desired around the coarse match) stacked to six
    channels: four stride-2 convolutions, then two linear layers. The last layer starts at
    zero, so an untrained refiner returns the coarse matches."""

    HIDDEN = 64
    """Width of the last hidden layer (what a ``match_certainty`` head reads)."""

    def __init__(self, width: int = 32, crop: int = 40, align: bool = False):
        super().__init__()
        self.crop, self.align = crop, align
        c1, c2, c3 = max(width // 2, 8), width, 2 * width
        side = crop
        for _ in range(4):
            side = (side + 1) // 2
        head = nn.Linear(self.HIDDEN, 2)
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.net = nn.Sequential(_conv(6, c1, 2), _conv(c1, c2, 2), _conv(c2, c3, 2), _conv(c3, c3, 2), nn.Flatten(),
                                 nn.Linear(c3 * side * side, self.HIDDEN), nn.GELU(), head)

    def crops(self, img: torch.Tensor, xy: torch.Tensor, grid: tuple[int, int], A: torch.Tensor | None = None) -> torch.Tensor:
        """img [B, 3, H, W], xy [B, N, 2] (patch units of ``grid``) -> [B, N, 3, crop, crop]:
        bilinear samples at 1-pixel spacing centred on each point (zeros outside the image);
        at a point on a pixel corner they are exactly the pixels around it. With ``A``
        [B, 2, 2] the sampling grid's offsets are mapped by A (pixel (u, v) of the crop is read
        at the point + A (u, v)): a crop rotated and scaled with the image's content."""
        B, C, H, W = img.shape
        N, c = xy.shape[1], self.crop
        px = xy.float() * torch.tensor([W / grid[1], H / grid[0]], device=img.device)  # [B, N, 2] pixels
        if A is None:
            first = px - c / 2.0  # each crop's top-left corner, pixels
            if bool(torch.isfinite(first).all()) and torch.equal(first, first.round()):
                return pixel_crops(img.float(), first.long(), c)  # samples at pixel centres: the pixels
        k = torch.arange(c, device=img.device, dtype=torch.float32) - (c - 1) / 2.0  # pixel offsets
        u, v = k.view(1, 1, 1, c), k.view(1, 1, c, 1)  # crop column, row offsets
        if A is None:
            gx, gy = px[..., 0, None, None] + u, px[..., 1, None, None] + v  # [B, N, 1, c], [B, N, c, 1]
        else:
            a = A.float().view(B, 1, 2, 2, 1, 1)
            gx = px[..., 0, None, None] + a[:, :, 0, 0] * u + a[:, :, 0, 1] * v  # [B, N, c, c]
            gy = px[..., 1, None, None] + a[:, :, 1, 0] * u + a[:, :, 1, 1] * v
        g = torch.stack([(2 * gx / W - 1).expand(B, N, c, c), (2 * gy / H - 1).expand(B, N, c, c)], dim=-1)
        out = F.grid_sample(img.float(), g.reshape(B, N * c, c, 2), align_corners=False)  # [B, C, N c, c]
        return out.view(B, C, N, c, c).permute(0, 2, 1, 3, 4)

    def forward(self, cur: torch.Tensor, des: torch.Tensor, coarse_xy: torch.Tensor, grid: tuple[int, int],
                return_hidden: bool = False, weights: torch.Tensor | None = None):
        """cur, des: normalised images [B, 3, H, W]; coarse_xy [B, N, 2] (desired patch units,
        no gradient taken) -> refined matches [B, N, 2], differentiable in the refiner's weights
        (and, with ``return_hidden``, the last hidden layer [B, N, HIDDEN] as well). With
        ``align`` the desired crops are cut in the frame of :func:`fit_similarity` of the
        coarse matches (``weights`` [B, N]: their confidence, default 1) and the regressed
        offset is mapped back by it."""
        B, N = coarse_xy.shape[:2]
        coarse = coarse_xy.detach().float()
        src = patch_positions(*grid, cur.device).expand(B, -1, -1)
        with torch.no_grad():
            A = fit_similarity(src, coarse, weights) if self.align else None
            own, other = self.crops(cur, src, grid), self.crops(des, coarse, grid, A)  # [B, N, 3, c, c] each, strided
            pair = own.new_empty(B, N, 2 * own.shape[2], *own.shape[3:])  # [B, N, 6, c, c]
            pair[:, :, :own.shape[2]], pair[:, :, own.shape[2]:] = own, other  # a cat; 0.14 against 0.40 ms
        hidden = self.net[:-1](pair.reshape(B * N, *pair.shape[2:]))
        offset = self.net[-1](hidden).view(B, N, 2).float()
        if A is not None:
            offset = offset @ A.transpose(1, 2)  # the crop frame's offset in the desired image
        refined = coarse + offset
        return (refined, hidden.view(B, N, -1)) if return_hidden else refined


def pixel_crops(img: torch.Tensor, first: torch.Tensor, c: int) -> torch.Tensor:
    """img [B, C, H, W], ``first`` [B, N, 2] the integer pixel (x, y) of each crop's top-left
    corner -> [B, N, C, c, c], the c x c pixels from there (zeros outside the image), as a view
    with the layout :meth:`FineMatcher.crops` returns. A bilinear sample at a pixel centre is that
    pixel, so this is what grid sampling there gives, read by indexing (the current image's crops
    around the patch centres, every step of a closed loop)."""
    B, C, H, W = img.shape
    N = first.shape[1]
    lo = max(0, -int(first.min()))  # the zero margins the crops need
    hi = max(0, int(first[..., 0].max()) + c - W, int(first[..., 1].max()) + c - H)
    padded = F.pad(img, (lo, hi, lo, hi))  # [B, C, H + lo + hi, W + lo + hi]
    Wp = W + lo + hi
    k = torch.arange(c, device=img.device)
    rows = first[..., 1, None] + lo + k  # [B, N, c]
    cols = first[..., 0, None] + lo + k
    index = (rows[..., :, None] * Wp + cols[..., None, :]).view(B, 1, N * c * c).expand(B, C, -1)
    out = torch.gather(padded.flatten(2), 2, index)  # [B, C, N c c]
    return out.view(B, C, N, c, c).permute(0, 2, 1, 3, 4)


def fit_similarity(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None,
                   iterations: int = 3, scale: float = 1.0, return_translation: bool = False):
    """The rotation-and-zoom A [B, 2, 2] (A = s R(theta)) of the weighted least-squares
    similarity dst ~ A src + t between point sets [B, N, 2] (translation fitted and dropped
    unless ``return_translation``: then (A, t [B, 2])), robust to outlying matches by iterative
    reweighting (Cauchy weights, residual ``scale`` in the points' units). As complex numbers
    with the weighted means removed, a = src, b = dst: z = sum w conj(a) b / sum w |a|^2. The
    zoom is clamped to [0.5, 2]; a pair with no weight gets the identity (and t = 0)."""
    B, N, _ = src.shape
    w0 = torch.ones(B, N, device=src.device) if weights is None else weights.detach().float()
    w0 = torch.nan_to_num(w0 * torch.isfinite(dst).all(dim=-1), nan=0.0)
    dst = torch.nan_to_num(dst.float(), nan=0.0)
    src = src.float()
    w = w0
    eye = torch.eye(2, device=src.device).expand(B, 2, 2)
    for _ in range(iterations):
        wn = w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)
        a = src - (wn[..., None] * src).sum(dim=1, keepdim=True)
        b = dst - (wn[..., None] * dst).sum(dim=1, keepdim=True)
        den = (wn * (a * a).sum(-1)).sum(1).clamp_min(1e-12)
        re = (wn * (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])).sum(1) / den
        im = (wn * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])).sum(1) / den
        A = torch.stack([torch.stack([re, -im], -1), torch.stack([im, re], -1)], -2)  # [B, 2, 2]
        r = (b - a @ A.transpose(1, 2)).norm(dim=-1)
        w = w0 / (1.0 + (r / scale) ** 2)
    s = torch.sqrt(re * re + im * im)
    A = A * (s.clamp(0.5, 2.0) / s.clamp_min(1e-12))[:, None, None]
    ok = (w0.sum(dim=1) > 1e-6) & (s > 1e-6)
    A = torch.where(ok[:, None, None], A, eye)
    if not return_translation:
        return A
    wn = (w / w.sum(dim=1, keepdim=True).clamp_min(1e-12))[..., None]
    t = (wn * dst).sum(dim=1) - ((wn * src).sum(dim=1, keepdim=True) @ A.transpose(1, 2)).squeeze(1)
    return A, torch.where(ok[:, None], t, torch.zeros_like(t))


def _gray(img: torch.Tensor):
    """An RGB image [3, H, W] (0-255, uint8 or float) as OpenCV's uint8 grey [H, W]."""
    import cv2
    import numpy as np

    return cv2.cvtColor(np.ascontiguousarray(img.permute(1, 2, 0).cpu().numpy().clip(0, 255).astype(np.uint8)), cv2.COLOR_RGB2GRAY)


LK_WINDOW = 15
"""``lucas_kanade_polish``: side in pixels of the Lucas-Kanade window (at the network's
resolution). Chosen on the near val pairs (docs/notebook.md): 11, 15 and 21 px windows give
median errors 2.1, 1.9 and 1.9 px, 15 the lowest direction term."""
LK_LEVELS = 2
"""``lucas_kanade_polish``: pyramid levels above the image itself."""


def _track(current, aligned, points, start):
    """OpenCV's pyramidal Lucas-Kanade (LK_WINDOW, LK_LEVELS, 30 iterations) of ``points``
    [N, 2] (float32, OpenCV pixels) of the grey image ``current`` into ``aligned``, started at
    ``start`` [N, 2]. -> (tracked [N, 2] float64, found [N] bool)."""
    import cv2
    import numpy as np

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    tracked, status, _err = cv2.calcOpticalFlowPyrLK(current, aligned, points.reshape(-1, 1, 2), start.reshape(-1, 1, 2).copy(),
                                                     winSize=(LK_WINDOW, LK_WINDOW), maxLevel=LK_LEVELS, criteria=criteria,
                                                     flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return tracked.reshape(-1, 2).astype(np.float64), status.reshape(-1).astype(bool)


@torch.no_grad()
def lucas_kanade_polish(current: torch.Tensor, desired: torch.Tensor, xy: torch.Tensor, grid: tuple[int, int],
                        weights: torch.Tensor | None = None, reach: float = 1.0) -> torch.Tensor:
    """The matches ``xy`` [B, N, 2] (desired patch units, current patch i's at row i) polished by
    pyramidal Lucas-Kanade tracking (OpenCV) of each current patch centre into the desired image,
    started at its match. The desired image is first warped into the current image's frame by
    the pair's robust similarity fit of the matches (:func:`fit_similarity` with ``weights``
    [B, N]), so that the translational tracker sees the in-plane rotation and zoom removed;
    the tracked point is mapped back. A point the tracker loses, or moves more than ``reach``
    patches from its match along either axis, keeps its match. ``current``, ``desired``: RGB
    images [B, 3, H, W], 0-255 (uint8 or float). No gradient; -> [B, N, 2] on ``xy``'s device."""
    import cv2
    import numpy as np

    B, N, _ = xy.shape
    H, W = current.shape[-2:]
    if grid[0] * grid[1] != N:
        raise ValueError(f"{N} matches for a {grid[0]} x {grid[1]} patch grid")
    scale = np.array([W / grid[1], H / grid[0]])  # pixels per patch unit, x and y
    src = patch_positions(*grid, xy.device).expand(B, -1, -1)
    A, t = fit_similarity(src * torch.tensor(scale, device=xy.device, dtype=torch.float32),
                          xy.float() * torch.tensor(scale, device=xy.device, dtype=torch.float32),
                          weights, scale=float(scale.mean()), return_translation=True)
    A, t = A.double().cpu().numpy(), t.double().cpu().numpy()
    p_cur = (src[0].double().cpu().numpy() * scale - 0.5).astype(np.float32).reshape(-1, 1, 2)  # OpenCV: pixel centres at integers
    q = xy.double().cpu().numpy() * scale  # [B, N, 2] desired pixels, centres at +0.5
    out = q.copy()
    for b in range(B):
        Ab, tb = A[b], t[b]
        if abs(np.linalg.det(Ab)) < 1e-9:
            continue
        # the desired image in the current one's frame: D'(x) = D(A x + t), in OpenCV's pixel convention
        M = np.concatenate([Ab, (tb + Ab @ np.full(2, 0.5) - 0.5)[:, None]], axis=1)
        des_w = cv2.warpAffine(_gray(desired[b]), M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
        start = (np.linalg.solve(Ab, (q[b] - tb).T).T - 0.5).astype(np.float32).reshape(-1, 1, 2)
        tracked, found = _track(_gray(current[b]), des_w, p_cur, start)
        back = (tracked + 0.5) @ Ab.T + tb
        ok = found & np.isfinite(back).all(axis=1)
        ok &= (np.abs(back - q[b]) <= reach * scale).all(axis=1)
        out[b, ok] = back[ok]
    return torch.from_numpy(out / scale).to(xy.device, torch.float32)


PLANE_LEVELS = 2
"""``plane_polish``: pyramid levels above the image on which ECC aligns the pair before the
image itself (coarse to fine: 32, 64 and 128 px at the network's 128). Chosen on a tuning set
of near pairs drawn apart from the training and validation data (docs/notebook.md)."""
PLANE_MIN_CC = 0.6
"""``plane_polish``: a pair whose aligned images correlate less than this (ECC's enhanced
correlation coefficient, in [-1, 1]) is polished by :func:`lucas_kanade_polish` instead. The
coefficient flags the pairs whose alignment failed (on the near val pairs it correlates -0.8
with the share of matches more than 6 px off); on the tuning pairs 0.6 gave the lowest
direction term of 0.4-0.8."""
PLANE_ITERATIONS = 50
"""``plane_polish``: ECC iterations per pyramid level, at most."""
PLANE_EPS = 1e-3
"""``plane_polish``: ECC stops on a level once an iteration changes the correlation
coefficient by less than this. At 1e-5 it ran to PLANE_ITERATIONS on most pairs; 1e-3 left the
direction term of the val pairs as it was (near 0.1108 -> 0.1118, cns 0.1387 -> 0.1383, default
0.2774 -> 0.2775; 1e-4 in between) and the tuning episodes drawn apart from the benchmark no
worse (32 of 36 against 30), at about a third of ECC's time in a closed loop near the goal
(docs/notebook.md, 2026-12-22)."""
PLANE_MARGIN = 1.0
"""``plane_polish``: a patch whose match on the plane lands farther than this many patches
outside the desired image keeps the similarity polish: it is not seen there, and beyond the
plane's horizon (large relative tilts) the homography sends it arbitrarily far (on default-pose
val pairs, thousands of patches). Chosen on the tuning pairs (0.5, 1, 2, 4 patches: direction
term 0.087, 0.086, 0.087, 0.088; without the rule 0.090)."""


def fit_homography(src, dst, weights, scales: tuple[float, ...] = (16.0, 8.0, 4.0)):
    """The homography H [3, 3] (numpy, H[2, 2] = 1) with dst ~ H src for point sets [N, 2]
    (numpy), by the weighted direct linear transform on Hartley-normalised points, reweighted
    once per entry of ``scales`` by Cauchy weights of the transfer error (in the points' units),
    so that outlying matches lose their say. None when the weights leave fewer than four points
    or the fit is degenerate."""
    import numpy as np

    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    w0 = np.where(np.isfinite(dst).all(axis=1), np.nan_to_num(np.asarray(weights, np.float64)), 0.0)
    dst = np.nan_to_num(dst)
    if (w0 > 1e-9).sum() < 4:
        return None

    def normaliser(pts, w):
        c = (w[:, None] * pts).sum(0) / w.sum()
        d = (w * np.linalg.norm(pts - c, axis=1)).sum() / w.sum()
        k = np.sqrt(2.0) / max(d, 1e-12)
        return np.array([[k, 0.0, -k * c[0]], [0.0, k, -k * c[1]], [0.0, 0.0, 1.0]])

    def dlt(w):
        T1, T2 = normaliser(src, w), normaliser(dst, w)
        x, y = (src @ T1[:2, :2].T + T1[:2, 2]).T
        u, v = (dst @ T2[:2, :2].T + T2[:2, 2]).T
        z, one = np.zeros_like(x), np.ones_like(x)
        rows = np.concatenate([np.stack([-x, -y, -one, z, z, z, u * x, u * y, u], 1),
                               np.stack([z, z, z, -x, -y, -one, v * x, v * y, v], 1)]) * np.sqrt(np.tile(w, 2))[:, None]
        H = np.linalg.inv(T2) @ np.linalg.svd(rows, full_matrices=False)[2][-1].reshape(3, 3) @ T1
        return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else None

    H = dlt(w0)
    for s in scales:
        if H is None:
            return None
        r = np.linalg.norm(apply_homography(H, src) - dst, axis=1)
        H = dlt(w0 / (1.0 + (r / s) ** 2))
    if H is None or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-9:
        return None
    return H


def apply_homography(H, pts):
    """Points [N, 2] (numpy) mapped by the homography H [3, 3]."""
    import numpy as np

    q = pts @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def ecc_homography(current, desired, H0, levels: int = PLANE_LEVELS, iterations: int = PLANE_ITERATIONS,
                   eps: float = PLANE_EPS):
    """OpenCV's ECC image alignment (enhanced correlation coefficient) of two grey images
    [H, W] (uint8): the homography H [3, 3] (OpenCV pixel coordinates, desired = H current)
    that maximises the correlation of ``current`` with ``desired`` warped back by it, refined
    from ``H0`` coarse to fine over ``levels`` Gaussian pyramid levels. -> (H, coefficient);
    the coefficient is -1 (and H is H0) where ECC fails to converge."""
    import cv2
    import numpy as np

    H, cc = np.asarray(H0, np.float64), -1.0
    pyramid = [(current.astype(np.float32), desired.astype(np.float32))]
    for _ in range(levels):
        pyramid.append((cv2.pyrDown(pyramid[-1][0]), cv2.pyrDown(pyramid[-1][1])))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    for level in range(levels, -1, -1):
        T = np.diag([0.5 ** level, 0.5 ** level, 1.0])  # pyrDown: full-resolution pixel x sits at x / 2
        try:
            cc, Hl = cv2.findTransformECC(pyramid[level][0], pyramid[level][1], (T @ H @ np.linalg.inv(T)).astype(np.float32),
                                          cv2.MOTION_HOMOGRAPHY, criteria, None, 5 if level == 0 else 3)
        except cv2.error:
            return np.asarray(H0, np.float64), -1.0
        H = np.linalg.inv(T) @ Hl.astype(np.float64) @ T
        H = H / H[2, 2]
    return H, float(cc)


@torch.no_grad()
def plane_polish(current: torch.Tensor, desired: torch.Tensor, xy: torch.Tensor, grid: tuple[int, int],
                 weights: torch.Tensor | None = None, confidence: torch.Tensor | None = None,
                 reach: float = 1.0, starts: torch.Tensor | None = None, return_maps: bool = False):
    """The matches ``xy`` [B, N, 2] (desired patch units) replaced by the ground plane's motion
    plus tracked parallax: per pair a homography is fitted to the matches (:func:`fit_homography`,
    weighted by ``weights`` times the dual-softmax ``confidence`` squared, so that the distinctive
    patches lead and the repetitive texture, where a match can be a period off, follows), ECC
    aligns the two images with it as the start (:func:`ecc_homography`), and each current patch
    centre is tracked by pyramidal Lucas-Kanade from its place on the plane into the desired image
    warped by it (a patch off the plane, on an object, moves by its parallax; at most ``reach``
    patches), then mapped by the homography. Where the images align worse than PLANE_MIN_CC, or
    no fit exists, the pair gets :func:`lucas_kanade_polish` instead, and so does a patch whose
    match on the plane lands more than PLANE_MARGIN patches outside the desired image. ``current``, ``desired``: RGB
    [B, 3, H, W], 0-255. ``starts`` [B, 3, 3] (``model.track_plane``): per pair a homography
    (OpenCV pixels, desired = H current; NaN: none) ECC starts from on the image alone, the
    previous step's in a closed loop; where it aligns to PLANE_MIN_CC or better it replaces the
    fit and the pyramid. No gradient. -> (matches [B, N, 2] on ``xy``'s device, the alignment's
    coefficient [B], -1 where it failed), and with ``return_maps`` the homographies [B, 3, 3]
    the plane's matches came from (NaN where the pair took the fallback)."""
    import cv2
    import numpy as np

    B, N, _ = xy.shape
    H_img, W = current.shape[-2:]
    if grid[0] * grid[1] != N:
        raise ValueError(f"{N} matches for a {grid[0]} x {grid[1]} patch grid")
    scale = np.array([W / grid[1], H_img / grid[0]])
    p = patch_positions(*grid).double().numpy() * scale - 0.5  # current patch centres, OpenCV pixels
    q = xy.double().cpu().numpy() * scale - 0.5
    w = np.ones((B, N)) if weights is None else weights.detach().double().cpu().numpy()
    if confidence is not None:
        w = w * np.clip(confidence.detach().double().cpu().numpy(), 1e-6, None) ** 2
    out, coefficient = q.copy(), np.full(B, -1.0)
    on_plane = np.zeros((B, N), bool)  # where the plane's match is taken
    lower = -0.5 - PLANE_MARGIN * scale  # OpenCV pixels: the image widened by PLANE_MARGIN patches
    upper = np.array([W, H_img]) - 0.5 + PLANE_MARGIN * scale
    maps = np.full((B, 3, 3), np.nan)
    starts = None if starts is None else starts.detach().double().cpu().numpy()
    for b in range(B):
        cur, des = _gray(current[b]), _gray(desired[b])
        H = None
        if starts is not None and np.isfinite(starts[b]).all():
            Hs, cc = ecc_homography(cur, des, starts[b], levels=0)
            if cc >= PLANE_MIN_CC:
                H, coefficient[b] = Hs, cc
        if H is None:
            H0 = fit_homography(p, q[b], w[b])
            if H0 is None:
                continue
            H, coefficient[b] = ecc_homography(cur, des, H0)
            if coefficient[b] < PLANE_MIN_CC:  # the coarse levels can lose a fine texture: the image alone
                H1, cc1 = ecc_homography(cur, des, H0, levels=0)
                if cc1 > coefficient[b]:
                    H, coefficient[b] = H1, cc1
            if coefficient[b] < PLANE_MIN_CC:
                continue
        maps[b] = H
        aligned = cv2.warpPerspective(des, H, (W, H_img), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_REPLICATE)
        tracked, found = _track(cur, aligned, p.astype(np.float32), p.astype(np.float32))
        ok = found & np.isfinite(tracked).all(axis=1) & (np.abs(tracked - p) <= reach * scale).all(axis=1)
        moved = apply_homography(H, np.where(ok[:, None], tracked, p))
        on_plane[b] = np.isfinite(moved).all(axis=1) & (moved >= lower).all(axis=1) & (moved <= upper).all(axis=1)
        out[b] = np.where(on_plane[b][:, None], moved, q[b])
    result = torch.from_numpy((out + 0.5) / scale).to(xy.device, torch.float32)
    rest = torch.from_numpy(~on_plane)  # [B, N]: patches the plane does not place
    pairs = rest.any(dim=1).nonzero().squeeze(1)
    if len(pairs):
        lk = lucas_kanade_polish(current[pairs], desired[pairs], xy[pairs.to(xy.device)], grid,
                                 None if weights is None else weights[pairs.to(weights.device)], reach)
        result[pairs.to(xy.device)] = torch.where(rest[pairs].unsqueeze(-1).to(xy.device), lk, result[pairs.to(xy.device)])
    cc = torch.from_numpy(coefficient).to(xy.device, torch.float32)
    return (result, cc, torch.from_numpy(maps)) if return_maps else (result, cc)


def argmax_centres(S: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Centre (x, y) in patch units of each row's most probable desired patch, [B, N, 2]."""
    W16 = grid[1]
    best = S.argmax(dim=-1)
    return torch.stack([(best % W16).float() + 0.5, (best // W16).float() + 0.5], dim=-1)


def local_expectation(S: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """The S-weighted mean of the patch centres within one patch (3 x 3) of each row's argmax,
    [B, N, 2] in patch units: the coarse match with what sub-patch position S holds."""
    H, W = grid
    c = argmax_centres(S, grid)  # [B, N, 2]
    xy = patch_positions(H, W, S.device)  # [N_d, 2]
    near = ((xy[None, None] - c[:, :, None]).abs() <= 1.0).all(dim=-1)  # [B, N, N_d]
    w = S.float() * near
    return (w @ xy) / w.sum(dim=-1, keepdim=True).clamp_min(1e-12)
