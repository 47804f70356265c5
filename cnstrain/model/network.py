"""CNSNet: the whole policy network, stage by stage (paper, Fig. 2; shapes in docs/model.md).

    uint8 images -> normalise -> (1) coarse features (ViT) -> (2) matching transformer
    -> (3) score matrix S + dual-softmax confidence [-> (3b) refined matches, model.refine]
    -> (4) representation P | S | M
    -> (5) fine CNN features, fused by convolutions -> (6) controller -> (log-norm, direction)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .backbone import RopeViT
from .config import ModelConfig
from .controller import Controller, displacements
from .fine import FineCNN, Fusion
from .align import map_points, robust_map, turn_map, warp_to_current
from .matching import MatchingTransformer, score_matrix, true_score_matrix
from .refine import FineMatcher, argmax_centres, local_expectation, lucas_kanade_polish, plane_polish
from .pretrained import pretrained_backbone
from .representation import representation_channels, representation_M, representation_P, representation_S
from .rope import patch_positions
from .velocity import velocity


class ServoOutput(NamedTuple):
    log_norm: torch.Tensor
    """[B] predicted log-norm l of the normalised velocity (fp32)."""
    direction: torch.Tensor
    """[B, 6] predicted direction [nu; omega], not unit length (fp32)."""
    scores: torch.Tensor
    """[B, N_c, N_d] score matrix S (rows sum to 1, fp32), patches row-major."""
    confidence: torch.Tensor
    """[B, N_c] dual-softmax confidence C^i (fp32), the gravity centres' weights."""
    grid: tuple[int, int]
    """(H16, W16) patch grid of both images."""
    log_scores: torch.Tensor | None = None
    """[B, N_c, N_d] log S (fp32, finite), for the matching loss."""
    refined_xy: torch.Tensor | None = None
    """[B, N_c, 2] refined matches in desired patch units (``model.refine``), for its loss."""
    visibility_logit: torch.Tensor | None = None
    """[B, N_c] logit that current patch i is seen in the desired image (``model.refine``)."""
    certainty_logit: torch.Tensor | None = None
    """[B, N_c] logit that the refined match of patch i is within the refiner's reach of the
    truth (``model.match_certainty``)."""
    polished_xy: torch.Tensor | None = None
    """[B, N_c, 2] the refined matches polished by Lucas-Kanade tracking (``model.refine_lk``;
    against the ground plane's motion with ``model.refine_plane``),
    desired patch units, no gradient: what the controller reads then."""

    coarse_xy: torch.Tensor | None = None
    """[B, N_c, 2] the coarse matches (argmax centres) in desired patch units, where S does not
    index the desired image's own patches (``model.align_passes``: S is over the aligned image's);
    None: the argmax centres of ``log_scores`` / ``scores``."""
    turn_logits: torch.Tensor | None = None
    """[B, 4] (``model.turn_head``) the learned score of each quarter turn of the desired image."""
    align_map: torch.Tensor | None = None
    """[B, 3, 3] (``model.align_passes``) the map from the aligned image, in the current image's
    frame, to the desired image (patch units): what S and the refiner saw is desired(H p)."""
    plane_map: torch.Tensor | None = None
    """[B, 3, 3] (``model.refine_plane``) the ground plane's homography the polished matches came
    from (OpenCV pixels of the network's images, desired = H current; NaN where the pair took
    the fallback): a closed loop's next start with ``model.track_plane``."""

    read_rows: torch.Tensor | None = None
    """[B, N_c, N_d] (``model.refine``) the score matrix a perfect matcher would give at
    :attr:`read_xy` (bilinear, without the weights ``scores`` carries): what a closed loop's
    gravity centres read, computed once here."""

    @property
    def read_xy(self) -> torch.Tensor | None:
        """The matches a refined-match controller read: the polished ones with
        ``model.refine_lk``, else the refined ones (None without a refiner)."""
        return self.polished_xy if self.polished_xy is not None else self.refined_xy

    def velocity(self) -> torch.Tensor:
        """[B, 6] normalised velocity sigma(l) dir / |dir|."""
        return velocity(self.log_norm, self.direction)


class DesiredFeatures(NamedTuple):
    """What a closed loop computes once per goal (:meth:`CNSNet.encode_desired`): the parts of a
    step that read the desired image alone, for each of its four quarter turns (a policy that
    tracks the turn sees every one of them). Index k holds the features of
    ``torch.rot90(desired, k, dims=(-2, -1))``."""

    coarse: torch.Tensor
    """[4, B, N, C] the backbone's coarse features (step 1)."""
    fine: torch.Tensor
    """[4, B, C_f, H16, W16] the fine CNN's features (step 5)."""
    own: torch.Tensor | None = None
    """[4, B, N, C] the coarse features through the matcher's leading self layers
    (:meth:`MatchingTransformer.own`), which read the desired image alone (step 2's start)."""

    def turned(self, k: int) -> "DesiredFeatures":
        """The same for the desired image turned by k quarter turns (index j: its turn by j)."""
        order = [(k + j) % 4 for j in range(4)]
        return DesiredFeatures(self.coarse[order], self.fine[order], None if self.own is None else self.own[order])


class TurnHead(nn.Module):
    """The learned score of a quarter turn (``model.turn_head``) from the current features
    after cross attention with the turned desired image, f [M, N, C], and their dual-softmax
    confidence c [M, N]: ``scale * mean_i c_i + mean_i mlp([f_i, c_i])``. It starts as the
    mean-confidence rule (``scale`` 100: a difference of 0.01 in mean confidence is one unit of
    logit; the MLP's last layer at zero), which the MLP then corrects: the patches that tell
    the turns apart are few on a repetitive texture."""

    def __init__(self, width: int, hidden: int = 64):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(100.0))
        self.mlp = nn.Sequential(nn.Linear(width + 1, hidden), nn.GELU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, f: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """-> [M] logits."""
        f, c = f.float(), c.float()
        return self.scale * c.mean(dim=-1) + self.mlp(torch.cat([f, c.unsqueeze(-1)], dim=-1)).squeeze(-1).mean(dim=-1)


class CNSNet(nn.Module):
    """The network. With ``load_pretrained=False`` a configured pretrained backbone is built
    with empty weights (for :func:`cnstrain.model.load_model`, which fills them)."""

    def __init__(self, config: ModelConfig, load_pretrained: bool = True):
        super().__init__()
        self.config = c = config
        self.backbone = pretrained_backbone(c, load_pretrained)
        if self.backbone is None:
            self.backbone = RopeViT(c.width, c.depth, c.heads, c.patch, c.mlp_ratio, c.rope_theta)
            if c.freeze_backbone:
                self.backbone.requires_grad_(False)
        self.register_buffer("mean", torch.tensor(self.backbone.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.backbone.std).view(1, 3, 1, 1), persistent=False)
        self.matcher = MatchingTransformer(c.width, c.heads, c.matching_layers, c.mlp_ratio, c.rope_theta)
        if c.refine:
            self.refiner = FineMatcher(c.refine_width, c.refine_crop, c.refine_align)
            self.visibility = nn.Linear(c.width, 1)
            if c.match_certainty:
                h = FineMatcher.HIDDEN
                self.certainty = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, 1))
        if c.turn_head:
            self.turn_head = TurnHead(c.width)
        self.fine = FineCNN(c.fine_width)
        self.fusion = Fusion(representation_channels(c.representation, c.anchors), c.fine_width, c.controller_width)
        self.controller = Controller(c.controller_width, c.controller_depth, c.heads, c.mlp_ratio, c.rope_theta,
                                     c.controller_head)

    def normalise(self, img: torch.Tensor) -> torch.Tensor:
        """uint8 RGB [B, 3, H, W] -> float [B, 3, H, W], (x / 255 - mean) / std."""
        if img.dtype != torch.uint8:
            raise TypeError(f"CNSNet takes uint8 RGB images, got {img.dtype}")
        return (img.float() / 255.0 - self.mean) / self.std

    def representation(self, S: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """S [B, N_c, N_d] -> [B, R, H16, W16] (R = K*K for P and S, 4 for M), fp32."""
        kind = self.config.representation
        if kind == "P":
            return representation_P(S, grid, self.config.anchors)
        if kind == "S":
            return representation_S(S, grid, self.config.anchors)
        return representation_M(S, grid, patch_positions(*grid, S.device))

    @staticmethod
    def patch_coordinates(grid: tuple[int, int], device=None) -> torch.Tensor:
        """Patch centres (x, y) scaled to [-1, 1] over the image, [1, 2, H16, W16]."""
        xy = patch_positions(*grid, device) / torch.tensor([grid[1] / 2.0, grid[0] / 2.0], device=device) - 1
        return xy.T.reshape(1, 2, *grid)

    @torch.no_grad()
    def encode_desired(self, desired: torch.Tensor) -> DesiredFeatures:
        """uint8 RGB [B, 3, H, W] -> the desired image's own features, for ``forward``'s
        ``desired_feats`` (no gradient: a closed loop's cache; training computes them live)."""
        x = self.normalise(torch.cat([torch.rot90(desired, k, dims=(-2, -1)) for k in range(4)]))  # [4B, ...]
        B, p = desired.shape[0], self.config.patch
        coarse, fine = self.backbone(x), self.fine(x)
        own = self.matcher.own(coarse, (x.shape[-2] // p, x.shape[-1] // p))
        return DesiredFeatures(coarse.view(4, B, *coarse.shape[1:]), fine.view(4, B, *fine.shape[1:]),
                               own.view(4, B, *own.shape[1:]))

    def forward(self, current: torch.Tensor, desired: torch.Tensor, match_xy: torch.Tensor | None = None,
                teacher: float = 0.0, turns: torch.Tensor | None = None, start: torch.Tensor | None = None,
                plane_start: torch.Tensor | None = None, desired_feats: DesiredFeatures | None = None) -> ServoOutput:
        """current, desired: uint8 RGB [B, 3, H, W], H and W multiples of the patch;
        ``match_xy`` [B, N16, 2]: the ground-truth matches, read when
        ``config.matches_from == "truth"`` (then required) or ``teacher`` > 0.

        ``teacher`` in [0, 1] (training only): the representation is built from
        ``teacher * S_true + (1 - teacher) * S`` on the rows of seen patches (S elsewhere), so
        the controller can learn on a perfect matcher first and be handed over to the learned
        one; ``scores`` is that mix, ``log_scores`` the learned S's (what the matching loss
        trains).

        With ``config.refine`` the controller reads instead the refined matches spread
        bilinearly (a perfect matcher's S at the refined positions), each row weighted by the
        patch's predicted visibility (its match certainty with ``match_certainty``), both without gradient from the velocity loss (their own
        losses train them); teacher forcing then mixes every row with the truth (zero rows for
        unseen patches, as the truth controller learned them). ``scores`` is what the
        controller read.

        In a closed loop (cnstrain.policy.NeuralPolicy): ``start`` [B, 3, 3], an alignment map
        (patch units, as ``align_map``) the desired image is warped by and matched once, instead
        of the search and the alignment passes (``model.track_align``: the previous step's,
        :meth:`next_alignment`); ``plane_start`` [B, 3, 3], where the plane polish's ECC starts
        (``model.track_plane``: the previous step's ``plane_map``); ``desired_feats``: the desired
        image's own features (:meth:`encode_desired` of ``desired``, once per goal), which the
        step then reads instead of computing them (inference only: they carry no gradient)."""
        if current.shape != desired.shape or current.dim() != 4 or current.shape[1] != 3:
            raise ValueError(f"expected two [B, 3, H, W] images of one shape, got {tuple(current.shape)} and {tuple(desired.shape)}")
        B, _, H, W = current.shape
        p = self.config.patch
        if H % p or W % p:
            raise ValueError(f"image size {H} x {W} is not a multiple of the patch {p}")
        grid = (H // p, W // p)
        x = self.normalise(torch.cat([current, desired], dim=0))  # [2B, 3, H, W]
        refined = vis_logit = cert_logit = polished = coarse_xy = H = turn_logits = plane_map = read_rows = None
        ctrl_xy = ctrl_w = None  # the matches the "error" head reads: [B, N, 2] patch units, [B, N]

        if self.config.matches_from == "truth":
            # (1-3) a perfect matcher: S from the ground truth (the controller-alone diagnostic).
            if match_xy is None:
                raise ValueError("a model with matches_from = 'truth' needs the batch's match_xy")
            S, confidence = true_score_matrix(match_xy.to(x.device), grid)
            log_S = None
            ctrl_xy, ctrl_w = match_xy.to(x.device), confidence
        else:
            des_seen = x[B:]  # the desired image S is over
            if self.config.align_passes:
                # (1-3) on the desired image aligned to the current one (wide viewpoint changes).
                S, confidence, log_S, f_cur, H, des_seen, turn_logits = self._align(x, grid, turns, start, desired_feats)
                coarse_xy = map_points(H, argmax_centres(S, grid))
            else:
                # (1) coarse features, both images in one batch (the desired one's given or computed).
                feats_cur, feats_des = self._features(x[:B], x[B:], None if desired_feats is None else desired_feats.coarse[0])
                # (2) make them distinctive.
                f_cur, f_des = self.matcher(feats_cur, feats_des, grid)  # [B, N, C] each
                # (3) probabilistic matching (fp32).
                S, confidence, log_S = score_matrix(f_cur, f_des, self.config.temperature, return_log=True)  # [B, N, N], [B, N]
                if self.config.rotation_search:
                    S, confidence, log_S, f_cur = self._quarter_turn_search(feats_cur, x[B:], grid, S, confidence, log_S,
                                                                            f_cur, desired_feats)
            if self.config.refine:
                # (3b) sub-patch refinement and visibility; the controller reads those.
                refined, hidden = self.refiner(x[:B], des_seen, local_expectation(S, grid), grid, return_hidden=True,
                                               weights=confidence)
                vis_logit = self.visibility(f_cur).squeeze(-1).float()  # [B, N]
                if self.config.match_certainty:
                    cert_logit = self.certainty(hidden).squeeze(-1).float()  # [B, N]
                if H is not None:  # back into the desired image's own coordinates
                    refined = map_points(H, refined)
                ctrl_w = torch.sigmoid((vis_logit if cert_logit is None else cert_logit).detach())
                if H is not None:  # a match the map sends off to infinity is not seen
                    lost = ~torch.isfinite(refined).all(dim=-1)
                    refined = torch.where(lost.unsqueeze(-1), torch.zeros_like(refined), refined)
                    ctrl_w = torch.where(lost, torch.zeros_like(ctrl_w), ctrl_w)
                ctrl_xy = refined.detach()
                if self.config.refine_plane:
                    polished, _, plane_map = plane_polish(current, desired, ctrl_xy, grid, ctrl_w, confidence,
                                                          starts=plane_start, return_maps=True)
                    ctrl_xy = polished
                elif self.config.refine_lk:
                    polished = ctrl_xy = lucas_kanade_polish(current, desired, ctrl_xy, grid, ctrl_w)
                read_rows = true_score_matrix(ctrl_xy, grid)[0]
                S_ctrl = read_rows * ctrl_w.unsqueeze(-1)
                if teacher > 0.0:
                    if match_xy is None:
                        raise ValueError("teacher > 0 needs the batch's match_xy")
                    S_true, seen = true_score_matrix(match_xy.to(x.device), grid)
                    S_ctrl = teacher * S_true + (1.0 - teacher) * S_ctrl
                    ctrl_xy = torch.where(seen.unsqueeze(-1) > 0, teacher * match_xy.to(x.device) + (1.0 - teacher) * ctrl_xy, ctrl_xy)
                    ctrl_w = teacher * seen + (1.0 - teacher) * ctrl_w
                S = S_ctrl
            elif teacher > 0.0:
                if match_xy is None:
                    raise ValueError("teacher > 0 needs the batch's match_xy")
                S_true, seen = true_score_matrix(match_xy.to(x.device), grid)
                mix = teacher * S_true + (1.0 - teacher) * S
                S = torch.where(seen.unsqueeze(-1) > 0, mix, S)
            if ctrl_xy is None:
                ctrl_xy, ctrl_w = local_expectation(S, grid), confidence
        log_norm, direction = self._control(x, grid, S, ctrl_xy, ctrl_w,
                                            None if desired_feats is None else desired_feats.fine[0])
        return ServoOutput(log_norm, direction, S, confidence, grid, log_S, refined, vis_logit, cert_logit, polished,
                           coarse_xy, turn_logits, H, plane_map, read_rows)

    def _control(self, x, grid, S, ctrl_xy, ctrl_w, fine_des=None):
        """Steps (4)-(6) on normalised images x [2B, 3, H, W] (current then desired) and the score
        matrix S the controller reads; the "error" head also reads the matches ctrl_xy and their
        weights ctrl_w; ``fine_des`` [B, Cf, H16, W16]: the desired image's fine features, if
        already computed. -> (log_norm [B], direction [B, 6])."""
        B = x.shape[0] // 2
        # (4) the conditioning representation (fp32).
        rep = self.representation(S, grid)  # [B, R, H16, W16]
        # (5) fine features and fusion.
        fine = self.fine(x) if fine_des is None else torch.cat([self.fine(x[:B]), fine_des])  # [2B, Cf, H16, W16]
        coords = self.patch_coordinates(grid, x.device).expand(B, -1, -1, -1)  # [B, 2, H16, W16]
        fused = self.fusion(rep, fine[:B], fine[B:], coords)  # [B, C', H16, W16]
        # (6) the controller.
        if self.config.controller_head == "error":
            return self.controller(fused, displacements(ctrl_xy, grid), ctrl_w)
        return self.controller(fused)

    def control(self, current: torch.Tensor, desired: torch.Tensor, match_xy: torch.Tensor, weights: torch.Tensor):
        """The controller (steps 4-6) on given matches instead of the network's own: ``match_xy``
        [B, N, 2] (desired patch units, finite), ``weights`` [B, N], read as the refined matches
        and their weights are (the bilinear S of the matches times the weights). For diagnostics:
        what the trained controller makes of other matches (``cnstrain val --match-oracle``).
        -> (log_norm [B], direction [B, 6])."""
        B, _, H, W = current.shape
        grid = (H // self.config.patch, W // self.config.patch)
        x = self.normalise(torch.cat([current, desired], dim=0))
        xy, w = match_xy.to(x.device).float(), weights.to(x.device).float()
        return self._control(x, grid, true_score_matrix(xy, grid)[0] * w.unsqueeze(-1), xy, w)

    @property
    def TURN_MARGIN(self) -> float:
        """``rotation_search``: a quarter turn replaces the desired image as given only when its
        mean confidence is more than 1 + TURN_MARGIN times the given one's (``config.turn_margin``;
        settable on an instance). On 192 validation pairs of near poses a margin of 0 turned 5 % of
        them with a matcher of December 2026 (a wrong turn spins the camera), 0.25 none; on cns
        poses (any in-plane rotation) it still picked the best turn for 82 % of the pairs (0.91 at
        margin 0)."""
        return self.__dict__.get("_turn_margin", self.config.turn_margin)

    @TURN_MARGIN.setter
    def TURN_MARGIN(self, value: float) -> None:
        self.__dict__["_turn_margin"] = float(value)

    def _features(self, cur: torch.Tensor, des: torch.Tensor, des_feats: torch.Tensor | None = None):
        """Step (1) for normalised current images [B, ...] and desired ones [M, ...] in one
        backbone call, or for the current ones alone where the desired ones' features
        ``des_feats`` [M, N, C] are given (a closed loop's cache). -> ([B, N, C], [M, N, C])."""
        if des_feats is not None:
            return self.backbone(cur), des_feats
        feats = self.backbone(torch.cat([cur, des]))
        return feats[:len(cur)], feats[len(cur):]

    def _coarse(self, cur, des_img, grid, current_is_image: bool = False, cur_own: bool = False):
        """Steps (1)-(3) against another desired image (normalised [B, 3, H, W]), from the
        current image's backbone features [B, N, C] (those through the matcher's leading self
        layers with ``cur_own``; or, with ``current_is_image``, the image itself, both in one
        backbone call): (S, confidence, log S, current features)."""
        if current_is_image:
            return self._coarse_from(*self._features(cur, des_img), grid)
        return self._coarse_from(cur, self.backbone(des_img), grid, cur_own=cur_own)

    def _coarse_from(self, feats_cur, feats_des, grid, cur_own: bool = False, des_own: bool = False):
        """Steps (2)-(3) from backbone features [B, N, C] of both images (either side through
        the matcher's leading self layers already with ``cur_own`` / ``des_own``): (S,
        confidence, log S, current features)."""
        g_cur, g_des = self.matcher(feats_cur, feats_des, grid, cur_own=cur_own, des_own=des_own)
        S, c, log_S = score_matrix(g_cur, g_des, self.config.temperature, return_log=True)
        return S, c, log_S, g_cur

    def _fits(self, S, H, grid, kind):
        """Per pair the RANSAC fit of ``kind`` to the coarse matches of S [M, N, N] (their 3 x 3
        expectations) mapped into the desired image by ``H`` [M, 3, 3]: a list of [3, 3] numpy
        maps, None where no fit exists."""
        src = patch_positions(*grid).double().numpy()
        dst = map_points(H, local_expectation(S, grid)).double().cpu().numpy()  # [M, N, 2] desired
        return [robust_map(src, dst[b], kind, self.config.align_threshold)[0] for b in range(len(dst))]

    @torch.no_grad()
    def next_alignment(self, out: ServoOutput) -> torch.Tensor | None:
        """``model.track_align``: the start of the next step of a closed loop, the similarity
        fitted to this output's final coarse matches in the desired image (the first alignment
        pass's fit, one step later) [B, 3, 3]; None unless every pair has one."""
        if out.align_map is None or out.log_scores is None:
            return None
        fits = self._fits(out.log_scores.exp(), out.align_map, out.grid, "similarity")
        if any(f is None for f in fits):
            return None
        return torch.from_numpy(np.stack(fits)).float()

    def _align(self, x, grid, turns=None, start=None, desired_feats=None):
        """``model.align_passes``: steps (1)-(3) on the desired image aligned to the current one
        (cnstrain.model.align), ``x`` [2B, 3, H, W] the normalised current then desired images.

        Start: the quarter turns ``turns`` [B] if given, else with ``rotation_search`` the best
        of the four, else the desired image as given. Each pass fits a map to the coarse matches
        so far (their 3 x 3 expectations, mapped into the desired image) by RANSAC, a similarity
        on the first pass and homographies after, warps the desired image by it and matches
        again; a pair whose fit fails keeps what it had. The best turn is the one with the
        highest mean confidence (TURN_MARGIN over the given orientation), of its first matching
        (``turn_select = "confidence"``), of the matching after its first alignment pass
        (``"aligned"``: each of the four is aligned), or by the learned score (``turn_head``).
        -> (S, confidence, log S, current features, H [B, 3, 3], the aligned desired image
        [B, 3, H, W], the turn head's logits [B, 4] or None), S over the aligned image's patches.
        ``desired_feats``: the turned desired images' backbone features, read instead of computed."""
        B, dev = x.shape[0] // 2, x.device
        des = x[B:]
        turn_logits = None
        if start is not None:  # a closed loop's tracked alignment: one matching, on the warped image
            H = start.to(dev, torch.float64)
            with torch.no_grad():
                seen = warp_to_current(des, H, grid)
            S, confidence, log_S, f_cur = self._coarse(x[:B], seen, grid, current_is_image=True)
            return S, confidence, log_S, f_cur, H.to(torch.float32), seen, turn_logits
        done = 0  # alignment passes already made
        # a closed loop's step (the goal's features given, no gradient): the current image's
        # features go through the matcher's leading self layers once, not once a matching, and
        # the desired image's come from the goal's cache
        reuse = desired_feats is not None and desired_feats.own is not None and not torch.is_grad_enabled()
        search = self.config.rotation_search and (turns is None or (self.config.turn_head and self.training))
        with torch.no_grad():  # only the last matching learns
            if search:
                # the four orientations in one batch (one backbone and one matcher call)
                turned = torch.cat([des] + [torch.rot90(des, k, dims=(-2, -1)) for k in (1, 2, 3)])
                feats_cur, feats_des = self._features(x[:B], turned,
                                                      None if desired_feats is None else desired_feats.coarse.flatten(0, 1))
                if reuse:
                    feats_cur, feats_des = self.matcher.own(feats_cur, grid), desired_feats.own.flatten(0, 1)
                parts = self._coarse_from(feats_cur.repeat(4, 1, 1), feats_des, grid, cur_own=reuse, des_own=reuse)
                H4 = torch.stack([turn_map(k, grid) for k in range(4) for _ in range(B)])  # [4B, 3, 3]
                seen4 = turned
                if self.config.turn_select == "aligned":
                    parts, H4, seen4 = self._align_pass(parts, H4, seen4, des.repeat(4, 1, 1, 1), feats_cur.repeat(4, 1, 1),
                                                        grid, "similarity", cur_own=reuse)
                    done = 1
                score = parts[1].mean(dim=-1).view(4, B).T  # [B, 4]
                if self.config.turn_head:
                    with torch.enable_grad():
                        turn_logits = self.turn_head(parts[3], parts[1]).view(4, B).T  # [B, 4]
                    chosen = turn_logits.argmax(dim=1)
                else:
                    other = score[:, 1:].argmax(dim=1) + 1
                    keep = score.gather(1, other[:, None]).squeeze(1) <= (1.0 + self.TURN_MARGIN) * score[:, 0]
                    chosen = torch.where(keep, torch.zeros_like(other), other)  # [B]
                if turns is not None:  # training: the given (true) turns are followed, the head still learns
                    chosen = turns.to(dev).long() % 4
                at = chosen * B + torch.arange(B, device=dev)  # rows of the chosen candidates
                S, confidence, log_S, f_cur = (t[at] for t in parts)
                H, seen = H4[at.cpu()], seen4[at]
            else:
                pick = [0] * B if turns is None else [int(k) % 4 for k in turns.tolist()]
                seen = torch.stack([torch.rot90(des[b], k, dims=(-2, -1)) for b, k in enumerate(pick)])
                feats_cur, feats_des = self._features(x[:B], seen, None if desired_feats is None else
                                                      torch.stack([desired_feats.coarse[k, b] for b, k in enumerate(pick)]))
                if reuse:
                    feats_cur = self.matcher.own(feats_cur, grid)
                    feats_des = torch.stack([desired_feats.own[k, b] for b, k in enumerate(pick)])
                S, confidence, log_S, f_cur = self._coarse_from(feats_cur, feats_des, grid, cur_own=reuse, des_own=reuse)
                H = torch.stack([turn_map(k, grid) for k in pick])
            for p in range(done, self.config.align_passes):
                kind = "similarity" if p == 0 else "homography"
                (S, confidence, log_S, f_cur), H, seen = self._align_pass((S, confidence, log_S, f_cur), H, seen, des,
                                                                          feats_cur, grid, kind,
                                                                          match=p < self.config.align_passes - 1,
                                                                          cur_own=reuse)
        if done == self.config.align_passes and not torch.is_grad_enabled():
            # the aligned search's own pass matched every pair against its final alignment
            # already (a pair whose fit failed, against its turned image): nothing to redo
            return S, confidence, log_S, f_cur, H.to(dev, torch.float32), seen, turn_logits
        # the last matching, of every pair against its final alignment, with gradient (the
        # current image's features again only where the backbone learns)
        learns = torch.is_grad_enabled() and any(q.requires_grad for q in self.backbone.parameters())
        S, confidence, log_S, f_cur = (self._coarse(x[:B], seen, grid, current_is_image=True) if learns
                                       else self._coarse(feats_cur, seen, grid, cur_own=reuse))
        return S, confidence, log_S, f_cur, H.to(dev, torch.float32), seen, turn_logits

    def _align_pass(self, parts, H, seen, des, feats_cur, grid, kind, match: bool = True, cur_own: bool = False):
        """One alignment pass over M pairs: fit ``kind`` to the coarse matches of ``parts`` (S,
        confidence, log S, current features), mapped into the desired images ``des`` [M, 3, H,
        W] by ``H`` [M, 3, 3]; where a fit exists, warp ``des`` by it (``seen``) and, with
        ``match``, match again (from the current images' backbone features ``feats_cur``,
        through the matcher's leading self layers already with ``cur_own``). -> (parts, H,
        seen), unchanged where the fit failed."""
        S = parts[0]
        fits = self._fits(S, H, grid, kind)
        ok = [b for b in range(len(fits)) if fits[b] is not None]
        if not ok:
            return parts, H, seen
        idx = torch.tensor(ok, device=S.device)
        H = H.clone()
        H[idx.cpu()] = torch.from_numpy(np.stack([fits[b] for b in ok])).to(H.dtype)
        seen = seen.index_copy(0, idx, warp_to_current(des[idx], H[idx.cpu()], grid))
        if match:
            new = self._coarse(feats_cur[idx], seen[idx], grid, cur_own=cur_own)
            parts = tuple(t.index_copy(0, idx, n) for t, n in zip(parts, new))
        return parts, H, seen

    def _quarter_turn_search(self, feats_cur, des, grid, S, confidence, log_S, f_cur, desired_feats=None):
        """``model.rotation_search``: the coarse matching of the current image (its backbone
        features ``feats_cur`` [B, N, C]) against the
        desired one turned by k quarter turns (k = 1, 2, 3; k = 0 is what is given); per pair
        the k with the highest mean confidence, if that is above (1 + TURN_MARGIN) times k = 0's,
        its S and log S re-indexed so that column j is again the desired image's own patch j (a
        quarter turn permutes the patches of a square grid exactly); returns (S, confidence,
        log S, the current features of the chosen k)."""
        H16, W16 = grid
        if H16 != W16:
            raise ValueError(f"rotation_search needs a square patch grid, got {H16} x {W16}")
        B = des.shape[0]
        index = torch.arange(H16 * W16, device=des.device).view(H16, W16)
        cands = [(S, confidence, log_S, f_cur)]
        for k in (1, 2, 3):
            f_des = (self.backbone(torch.rot90(des, k, dims=(-2, -1))) if desired_feats is None
                     else desired_feats.coarse[k])
            g_cur, g_des = self.matcher(feats_cur, f_des, grid)
            S_k, c_k, log_k = score_matrix(g_cur, g_des, self.config.temperature, return_log=True)
            back = torch.argsort(torch.rot90(index, k).flatten())  # turned position of each own patch
            cands.append((S_k[..., back], c_k, log_k[..., back], g_cur))
        score = torch.stack([c.mean(dim=-1) for _, c, _, _ in cands], dim=1)  # [B, 4]
        other = score[:, 1:].argmax(dim=1) + 1
        keep = score.gather(1, other[:, None]).squeeze(1) <= (1.0 + self.TURN_MARGIN) * score[:, 0]
        pick = torch.where(keep, torch.zeros_like(other), other)  # [B]
        return tuple(torch.stack(parts, dim=1)[torch.arange(B, device=des.device), pick] for parts in zip(*cands))

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]
