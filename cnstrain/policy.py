"""The neural policy behind :class:`cnsdata.control.policy.Policy`: images, K, d* -> camera velocity.

One step (paper, sections "Velocity Denormalization" and "Safe Velocity Control"):

1. resize both images to the network's square ``image_size`` (cv2.INTER_AREA);
2. run the network; decode the normalised velocity v~ = sigma(l) dir / |dir|;
3. denormalise: v_real = denormalize_velocity(v~, K_real, d*, K_can = canonical(image_size));
4. gravity centres X_g^c, X_g^d in patch units from S and the dual-softmax confidence; while
   |X_g^c - X_g^d| > 0.1 sqrt(N16) use the hybrid (2.5-D) law on the pose recovered from
   v_real, with the centres in the real camera's normalised coordinates; otherwise v_real.

The returned velocity is for gain 1 (the loop applies its own gain).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from cnsdata.geometry import (
    Intrinsics,
    denormalize_velocity,
    gravity_centres,
    hybrid_velocity,
    inverse_pbvs,
    use_hybrid,
)
from cnsdata.control.policy import Observation
from cnsdata.errors import UserError

from .model import CNSNet, load_model
from .model.network import DesiredFeatures
from .model.rope import patch_positions


@dataclass
class StepInfo:
    """What the last :meth:`NeuralPolicy.act` computed (for logs and tests)."""

    v_norm: np.ndarray
    """(6,) normalised velocity from the network."""
    v_real: np.ndarray
    """(6,) denormalised PBVS velocity."""
    xg_cur: np.ndarray
    """(2,) gravity centre of the current image, patch units at the network's resolution."""
    xg_des: np.ndarray
    """(2,) gravity centre of the matched desired points, patch units."""
    hybrid: bool
    """Whether the hybrid law produced the returned velocity."""
    velocity: np.ndarray
    """(6,) the returned velocity."""


@dataclass(frozen=True)
class CardSettings:
    """How an exported policy is meant to run, from the ``card.json`` beside its weights
    (written by ``cnstrain export``): what ``cnstrain eval`` applies unless told otherwise."""

    arrive: float = 0.0
    """Arrival threshold on the predicted normalised speed (0: none; ``export --arrive``)."""
    kalman: tuple[float, float] | None = None
    """(q, r) of the loop's Kalman smoothing of the command (None: none; ``export --kalman``)."""
    unsure: tuple[float, int, int] | None = None
    """(confidence, steps, after) of :class:`NeuralPolicy`'s ``unsure_confidence``,
    ``unsure_steps`` and ``unsure_after`` (None: none; ``export --unsure-confidence``)."""
    adaptive_gain: tuple[float, float, float] | None = None
    """(gain at zero, knee, least confidence) of :class:`NeuralPolicy`'s ``adaptive_gain``
    (None: none; ``export --adaptive-gain``)."""

    def unsure_options(self) -> dict:
        """The card's ``unsure`` as :class:`NeuralPolicy` keyword arguments (the gate off without one)."""
        return dict(zip(("unsure_confidence", "unsure_steps", "unsure_after"), self.unsure or (0.0, 10, 0)))


def card_settings(weights: Path) -> CardSettings:
    """The settings in the ``card.json`` beside ``weights`` (the defaults without a card);
    UserError naming the card if it is not one."""
    import json

    card = Path(weights).parent / "card.json"
    if not card.is_file():
        return CardSettings()
    try:
        d = json.loads(card.read_text())
        arrive = float(d.get("arrive", 0.0))
        k = d.get("kalman")
        kalman = None if k is None else (float(k["q"]), float(k["r"]))
        u = d.get("unsure")
        unsure = None if u is None else (float(u["confidence"]), u["steps"], u.get("after", 0))
        if unsure is not None and any(isinstance(n, bool) or not isinstance(n, int) for n in unsure[1:]):
            raise TypeError
        g = d.get("adaptive_gain")
        gain = None if g is None else adaptive_gain_values((g["at_zero"], g["knee"], g.get("confidence", 0.0)))
    except (ValueError, TypeError, AttributeError, KeyError):
        raise UserError("not a policy card (bad JSON, arrive, kalman, unsure or adaptive_gain value)",
                        card) from None
    if (not 0.0 <= arrive < 10.0 or (kalman is not None and not (kalman[0] > 0 and kalman[1] > 0))
            or (unsure is not None and not (0.0 < unsure[0] < 1.0 and unsure[1] >= 1 and unsure[2] >= 0))):
        raise UserError("arrive must be in [0, 10), kalman's q and r positive, unsure's confidence in "
                        "(0, 1), its steps at least 1 and its after at least 0", card)
    return CardSettings(arrive, kalman, unsure, gain)


def adaptive_gain_values(gain) -> tuple[float, float, float]:
    """``gain`` (gain at zero, knee[, least confidence]) as (gain at zero, knee, least
    confidence), the least confidence 0 where not given; ValueError saying why if it is not an
    adaptive gain."""
    try:
        values = [float(x) for x in gain]
        if len(values) not in (2, 3):
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"adaptive gain must be two or three numbers (gain at zero, knee, least confidence), "
                         f"got {gain!r}") from None
    at_zero, knee, confidence = (values + [0.0])[:3]
    if not (1.0 <= at_zero <= 100.0 and 0.0 < knee < float("inf") and 0.0 <= confidence < 1.0):
        raise ValueError(f"adaptive gain's gain at zero must be in [1, 100], its knee positive and its least "
                         f"confidence in [0, 1), got {at_zero:g}, {knee:g} and {confidence:g}")
    return at_zero, knee, confidence


def adaptive_gain_factor(speed: float, at_zero: float, knee: float) -> float:
    """The factor :class:`NeuralPolicy`'s ``adaptive_gain`` multiplies its command by at the
    predicted normalised speed ``speed``: ``1 + (at_zero - 1) exp(-speed / knee)``, ``at_zero``
    at rest, falling to 1 (the command as predicted) well above ``knee``."""
    return 1.0 + (at_zero - 1.0) * math.exp(-speed / knee)


class NeuralPolicy:
    """A trained :class:`CNSNet` acting through the Policy interface.

    ``hybrid``: use the hybrid/PBVS switch (False: always PBVS, the paper's Table I row 7);
    ``focal_aware``: denormalise for the real focal length (False: scene scale only, rows 5-6);
    ``amp``: run the network under bf16 autocast;
    ``arrive``: command zero once the network's predicted normalised speed sigma(l) (its
    estimate of the unit-world distance to the goal, |v*|) is below this: the policy judges
    itself arrived and holds still, so the loop's stop rule can end the episode (0: off).
    ``search_every``: with a model that aligns the pair (``model.align_passes``), the policy
    turns the desired image by the quarter turn it tracks before the network sees it and puts the
    turn back into the velocity exactly (:meth:`_aligned_step`); how often (in steps) the model
    searches the four turns again; in between it starts from the tracked one, one coarse pass
    instead of four (1: search every step). With ``model.track_align`` / ``model.track_plane`` a
    step also starts from the previous step's alignment (one coarse matching instead of two) and
    plane homography (ECC warm-started); the search steps and a step whose turn moved start
    afresh (docs/model.md).
    ``unsure_confidence``, ``unsure_steps``, ``unsure_after``: know when it does not know. Once
    the mean dual-softmax confidence of the coarse matching the controller read has stayed below
    ``unsure_confidence`` for ``unsure_steps`` steps in a row, counted from step
    ``unsure_after`` of the episode on (a wide start matches poorly until its first moves), the
    policy holds still for the rest of the episode and reports no estimate (``last_failed``), so
    the loop ends the episode as lost where the camera is, instead of following matches it
    cannot trust (0: off; chosen on tuning episodes, docs/notebook.md).
    ``adaptive_gain``: (gain at zero, knee[, least confidence]), or None for none. On a step whose
    mean match confidence is at least the least confidence (default 0), the command is
    multiplied by :func:`adaptive_gain_factor` of the network's predicted normalised speed: by
    the gain at zero near the goal, by nearly 1 (as predicted) far from it. Along its own trajectories a
    policy can predict a small fraction of the speed the goal asks for once the error left is
    one the image shows little of (docs/results.md, "How fast it closes"), so a closed loop
    crawls; an adaptive gain, as classical visual servoing uses one (large at small errors,
    smaller at large ones), speeds up that last part and leaves the wide moves as they were
    (chosen on tuning episodes, docs/notebook.md).
    """

    def __init__(self, model: CNSNet, hybrid: bool = True, focal_aware: bool = True,
                 device: str | torch.device = "cpu", amp: bool = False, name: str = "cnsv2", arrive: float = 0.0,
                 search_every: int = 10, unsure_confidence: float = 0.0, unsure_steps: int = 10,
                 unsure_after: int = 0, adaptive_gain: tuple[float, ...] | None = None):
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.hybrid, self.focal_aware, self.amp, self.name = hybrid, focal_aware, amp, name
        if not 0.0 <= arrive < 10.0:
            raise ValueError(f"arrive must be in [0, 10), got {arrive}")
        self.arrive = float(arrive)
        if search_every < 1:
            raise ValueError(f"search_every must be >= 1, got {search_every}")
        self.search_every = int(search_every)
        if not 0.0 <= unsure_confidence < 1.0 or unsure_steps < 1 or unsure_after < 0:
            raise ValueError(f"unsure_confidence must be in [0, 1), unsure_steps at least 1 and unsure_after at least 0, "
                             f"got {unsure_confidence}, {unsure_steps} and {unsure_after}")
        self.unsure_confidence, self.unsure_steps = float(unsure_confidence), int(unsure_steps)
        self.unsure_after = int(unsure_after)
        gain = None if adaptive_gain is None else adaptive_gain_values(adaptive_gain)
        self.adaptive_gain = None if gain is None or gain[0] == 1.0 else gain  # at zero 1: none
        self._doubtful = 0  # steps in a row with the mean confidence below unsure_confidence
        self.last_failed = False  # the last step held still: the policy does not trust its estimate
        self.last_confidence: float | None = None  # the last step's mean coarse-match confidence (None: no forward)
        self._turns: torch.Tensor | None = None  # the quarter turn the next step starts from
        self._start: torch.Tensor | None = None  # its alignment map (model.track_align)
        self._plane: torch.Tensor | None = None  # its plane homography (model.track_plane)
        self._goal: tuple[torch.Tensor, DesiredFeatures] | None = None  # the desired image and its features
        self._step = 0
        self.size = model.config.image_size
        self.patch = model.config.patch
        self.last: StepInfo | None = None
        self.needs_depth = model.config.matches_from == "truth"
        """A controller-alone diagnostic policy reads both depth maps and the true poses
        (privileged) to build its ground-truth matches; the loop renders the current depth."""

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs) -> "NeuralPolicy":
        """A policy from a model saved by :func:`cnstrain.model.save_model`: the .safetensors
        file, or a directory holding ``model.safetensors`` (a training checkpoint). UserError if
        it is missing or does not fit. ``kwargs`` go to the constructor; without ``arrive`` (or
        with None) the exported policy's own threshold is used (``card.json`` beside the weights,
        written by ``cnstrain export --arrive``; 0 without one), and so are its confidence gate
        and adaptive gain where ``kwargs`` leave them out or None."""
        path = Path(path)
        if path.is_dir():
            path = path / "model.safetensors"
        card = card_settings(path)
        if kwargs.get("arrive") is None:
            kwargs["arrive"] = card.arrive
        for key, value in card.unsure_options().items():  # the card's, where not given
            if kwargs.get(key) is None:
                kwargs[key] = value
        if kwargs.get("adaptive_gain") is None:
            kwargs["adaptive_gain"] = card.adaptive_gain
        return cls(load_model(path, kwargs.get("device", "cpu")), **kwargs)

    def _tensor(self, rgb: np.ndarray) -> torch.Tensor:
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected a uint8 RGB image [H, W, 3], got {rgb.dtype} {rgb.shape}")
        if rgb.shape[:2] != (self.size, self.size):
            rgb = cv2.resize(rgb, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].to(self.device)

    def reset(self, obs: Observation) -> None:
        """Forget the previous episode: its last step and, for an aligning model, the quarter
        turn it tracked (the desired image is resized again each step: it is cheap next to the
        network), so one policy object serves any sequence of episodes."""
        self.last = None
        self._turns, self._start, self._plane, self._goal, self._step = None, None, None, None, 0
        self._doubtful, self.last_failed, self.last_confidence = 0, False, None

    def _autocast(self):
        if self.amp:
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _true_matches(self, obs: Observation) -> torch.Tensor:
        from cnsdata.geometry import relative_pose
        from cnsdata.geometry.correspondence import coarse_matches

        d_cur, d_des = getattr(obs, "current_depth", None), getattr(obs, "desired_depth", None)
        if d_cur is None or d_des is None:
            raise ValueError("a matches_from = 'truth' policy needs the observation's current and desired depth")
        K = obs.K.scaled(self.size, self.size)
        grid = (self.size // self.patch,) * 2
        xy, _ = coarse_matches(d_cur, d_des, K, K, relative_pose(obs.T_world_des, obs.T_world_cur), grid)
        return torch.from_numpy(xy)[None].to(self.device)

    @property
    def unsure(self) -> bool:
        """Whether the policy no longer trusts its estimate this episode (``unsure_confidence``)."""
        return bool(self.unsure_confidence) and self._doubtful >= self.unsure_steps

    def act(self, obs: Observation) -> np.ndarray:
        if self.unsure:  # it stays so for the episode: nothing to compute
            self.last_failed, self.last_confidence = True, None
            return np.zeros(6)
        cur, des = self._tensor(obs.current_rgb), self._tensor(obs.desired_rgb)
        match_xy = self._true_matches(obs) if self.needs_depth else None
        if self.model.config.align_passes:
            out, k = self._aligned_step(cur, des)
        else:
            with torch.inference_mode(), self._autocast():
                out = self.model(cur, des, match_xy, desired_feats=self._desired_features(des))
            k = 0
        self._step += 1
        v_norm = out.velocity()[0].double().cpu().numpy()
        xy = patch_positions(*out.grid).double().numpy()  # [N, 2] patch centres, patch units
        xy_des = xy
        if k:  # the network saw the desired image turned by k quarter turns: back to its own
            from .model.align import map_points, turn_map, unturn_velocity

            v_norm = unturn_velocity(v_norm, k)
            xy_des = map_points(turn_map(k, out.grid).float()[None], torch.from_numpy(xy).float()[None])[0].double().numpy()
        K_can = Intrinsics.canonical(self.size)
        v_real = denormalize_velocity(v_norm, obs.K, obs.d_star, K_canonical=K_can, focal_aware=self.focal_aware)

        conf = out.confidence[0].double().cpu().numpy()
        self.last_confidence = float(conf.mean())
        counted = self._step > self.unsure_after  # self._step: this step's number plus one
        self._doubtful = self._doubtful + 1 if counted and self.last_confidence < self.unsure_confidence else 0
        xg_c, xg_d = gravity_centres(self._matching_rows(out), conf, xy, xy_des)
        n16 = out.grid[0] * out.grid[1]
        hybrid = self.hybrid and use_hybrid(xg_c, xg_d, n16)
        if hybrid:
            T_des_cur = inverse_pbvs(v_real)
            xn_c, xn_d = self.patch_to_normalized(np.stack([xg_c, xg_d]), obs.K)
            v = hybrid_velocity(T_des_cur, xn_c, xn_d, Z_des=obs.d_star)
        else:
            v = v_real
        if self.adaptive_gain is not None and self.last_confidence >= self.adaptive_gain[2]:
            v = v * adaptive_gain_factor(float(np.linalg.norm(v_norm)), *self.adaptive_gain[:2])
        if self.arrive and float(np.linalg.norm(v_norm)) < self.arrive:
            v = np.zeros(6)
        self.last = StepInfo(v_norm, v_real, xg_c, xg_d, hybrid, v)
        self.last_failed = self.unsure  # this step may have been the one too many
        return np.zeros(6) if self.last_failed else v

    def _desired_features(self, des: torch.Tensor) -> DesiredFeatures:
        """The desired image's own features (:meth:`CNSNet.encode_desired`, all four quarter
        turns), computed when the goal image changes and kept while it stays: each step then
        runs the backbone and the fine CNN on the current image alone."""
        if self._goal is None or not torch.equal(self._goal[0], des):
            with torch.inference_mode(), self._autocast():
                self._goal = (des.clone(), self.model.encode_desired(des))
        return self._goal[1]

    def _aligned_step(self, cur: torch.Tensor, des: torch.Tensor):
        """One forward of an aligning model (``model.align_passes``) with the quarter turn
        between the images taken out: the desired image is turned by k quarter turns, k the
        turn tracked from the previous steps (the network then sees at most the residual
        rotation, where it is most accurate, with the current view upright as in training,
        and the turn is put back exactly by :func:`cnstrain.model.align.unturn_velocity`). Every ``search_every`` steps, and at the
        first, the model searches the turns itself; where the alignment it ends with is turned
        by a quarter turn or more, k moves by that and the step is run again on the newly
        turned image. -> (the network's output on the turned pair, k)."""
        from .model.align import corner_shift, turn_of

        search = self._turns is None or self._step % self.search_every == 0
        goal = self._desired_features(des)
        k = 0 if self._turns is None else int(self._turns[0])
        start = None if search else self._start
        plane = self._plane
        for attempt in range(2):
            turned = torch.rot90(des, k, dims=(-2, -1)) if k else des
            kwargs = {"desired_feats": goal.turned(k)}
            if not search:
                kwargs["turns"] = torch.zeros(1, dtype=torch.long)
            if start is not None:
                kwargs["start"] = start
            if plane is not None:
                kwargs["plane_start"] = plane
            with torch.inference_mode(), self._autocast():
                out = self.model(cur, turned, **kwargs)
            extra = int(turn_of(out.align_map, out.grid, self.TURN_HYSTERESIS_DEG)[0])
            if extra == 0 or attempt == 1:
                break
            # the tracked maps are in the frame of the old turn: the new one starts afresh
            k, search, start, plane = (k + extra) % 4, False, None, None
        self._turns = torch.tensor([(k + extra) % 4])
        # what the next step starts from (model.track_align / track_plane), while the turn holds
        held, c = extra == 0, self.model.config
        self._start = self._plane = None
        if held and c.track_align and (c.track_within == 0 or
                                       float(corner_shift(out.align_map, out.grid)[0]) <= c.track_within):
            self._start = self.model.next_alignment(out)
        if held and c.track_plane and out.plane_map is not None and bool(torch.isfinite(out.plane_map).all()):
            self._plane = out.plane_map
        return out, k

    TURN_HYSTERESIS_DEG = 60.0
    """The tracked quarter turn moves only once the residual rotation left after it exceeds this
    (degrees): between 45 and 60 both neighbours serve, and flipping between them every step
    would change what the controller reads."""

    @staticmethod
    def _matching_rows(out) -> np.ndarray:
        """The score matrix of the matches the controller read, rows summing to 1 (what the
        gravity centres need): S itself, or with refined matches their bilinear spread without
        the visibility weights (``out.read_rows``; out.scores holds it times the weights, which
        would pull the desired centre towards the origin by up to a quarter: a spurious switch
        to the hybrid law)."""
        rows = out.scores if out.read_rows is None else out.read_rows
        return rows[0].double().cpu().numpy()

    def patch_to_normalized(self, xy_patches: np.ndarray, K_real: Intrinsics) -> np.ndarray:
        """Patch-unit points [N, 2] at the network's resolution -> normalised coordinates [N, 2]
        of the real camera (patch -> model pixels -> real pixels -> K_real^-1)."""
        px = np.asarray(xy_patches, dtype=np.float64) * self.patch  # model pixels (corner origin)
        px = px * np.array([K_real.width / self.size, K_real.height / self.size])
        return K_real.normalized(px)
