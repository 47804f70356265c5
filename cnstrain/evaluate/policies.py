"""Every policy the benchmark runs, by name or by path, behind :class:`cnsdata.control.policy.Policy`.

A POLICY argument is one of:

- a baseline name: ``pbvs-oracle`` (PBVS on the true pose, the ceiling), ``hybrid-oracle``
  (the hybrid law on the true pose, :mod:`.oracles`), ``canonical-oracle``
  (a perfect canonical-camera policy, see :mod:`.oracles`), ``sift-pbvs``, ``orb-pbvs``,
  ``sift-ibvs``, ``orb-ibvs`` (:mod:`cnsdata.control.baselines`), ``xfeat-pbvs``,
  ``xfeat-turns-pbvs``, ``xfeat-lighterglue-pbvs`` (learned features, the optional extra ``pretrained``:
  :mod:`.learned`);
- a training run directory (its latest complete checkpoint), a checkpoint folder
  (``RUN/checkpoints/step-N``) or a ``model.safetensors`` file: the neural policy.

Options: ``hybrid`` (neural: hybrid/PBVS switch, else PBVS only), ``focal_aware`` (neural and
canonical oracle: denormalise for the real focal length and d*, else not), ``kalman`` (smooth
any policy's velocity, :mod:`.smoothing`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cnsdata.control.baselines import BASELINES
from cnsdata.errors import UserError

ORACLES = ("pbvs-oracle", "hybrid-oracle", "canonical-oracle")
LEARNED_BASELINES = ("xfeat-pbvs", "xfeat-turns-pbvs", "xfeat-lighterglue-pbvs")
"""The learned-feature baselines (:mod:`.learned`; they need torch and the extra ``pretrained``)."""
NAMES = ORACLES + tuple(BASELINES) + LEARNED_BASELINES


@dataclass(frozen=True)
class PolicySpec:
    """What to build in each worker (picklable)."""

    policy: str
    """Baseline name, or the resolved path of a model.safetensors file."""
    hybrid: bool = True
    focal_aware: bool = True
    kalman: bool = False
    kalman_q: float = 1.0
    kalman_r: float = 1e-3
    arrive: float | None = None
    """Neural policy: command zero once its predicted normalised speed is below this (0: off;
    None: the exported policy's own threshold, from its card.json)."""
    unsure_confidence: float | None = None
    """Neural policy: hold still once its mean match confidence has stayed below this for
    ``unsure_steps`` steps (0: off; None: the exported policy's own, from its card.json)."""
    unsure_steps: int | None = None
    unsure_after: int | None = None
    """The first steps of an episode not counted for ``unsure_confidence``."""
    adaptive_gain: tuple[float, float, float] | None = None
    """Neural policy: (gain at zero, knee, least confidence) of its command's adaptive gain
    (gain at zero 1: none; None: the exported policy's own, from its card.json)."""
    dt: float = 1.0 / 50.0
    device: str = "cpu"
    torch_threads: int = 1

    @property
    def neural(self) -> bool:
        return self.policy not in NAMES

    def label(self) -> str:
        """A row label for tables."""
        if self.neural:
            p = Path(self.policy)
            parts = [p.parent.name if p.name == "model.safetensors" else p.name]
            if len(p.parents) >= 3 and p.parent.parent.name == "checkpoints":
                parts = [p.parents[2].name, p.parent.name]
            base = "cnsv2 " + "/".join(parts)
            extra = [] if self.hybrid else ["PBVS only"]
        else:
            base, extra = self.policy, []
        if (self.neural or self.policy == "canonical-oracle") and not self.focal_aware:
            extra.append("unaware")
        if self.kalman:
            extra.append("Kalman")
        if self.neural and self.arrive:
            extra.append(f"arrive {self.arrive:g}")
        if self.neural and self.unsure_confidence:
            extra.append(f"unsure below {self.unsure_confidence:g}" +
                         (f" for {self.unsure_steps}" if self.unsure_steps else "") +
                         (f" after {self.unsure_after}" if self.unsure_after else ""))
        if self.neural and self.adaptive_gain is not None and self.adaptive_gain[0] != 1.0:
            at_zero, knee, conf = self.adaptive_gain
            extra.append(f"gain x{at_zero:g} below {knee:g}" + (f" at confidence {conf:g}" if conf else ""))
        return base + (f" ({', '.join(extra)})" if extra else "")


def resolve_model_path(arg: str) -> Path:
    """A run dir, checkpoint folder or safetensors file -> the model.safetensors to load."""
    from cnstrain.checkpoint import model_file

    if not Path(arg).exists():
        raise UserError(f"not a policy name ({', '.join(NAMES)}) nor an existing path", arg)
    return model_file(arg)


def make_spec(policy: str, **options) -> PolicySpec:
    if policy in LEARNED_BASELINES:
        from cnstrain.model.xfeat import xfeat_module

        xfeat_module(f"the {policy} baseline")  # a missing extra fails here, before any worker starts
    if policy in NAMES:
        return PolicySpec(policy, **options)
    return PolicySpec(str(resolve_model_path(policy)), **options)


def card_spec(policy: str, **options) -> PolicySpec:
    """:func:`make_spec` for a policy run as its exported card says (``cnstrain eval`` and the
    benchmarks): for an exported neural policy, its card.json's arrive threshold, confidence
    gate, adaptive gain and Kalman filter, each where ``options`` leave it None or out."""
    opts = {k: v for k, v in options.items() if v is not None}
    if "adaptive_gain" in opts:  # (gain at zero, knee[, least confidence]) -> all three
        from cnstrain.policy import adaptive_gain_values

        opts["adaptive_gain"] = adaptive_gain_values(opts["adaptive_gain"])
    spec = make_spec(policy, **opts)
    if not spec.neural:
        return spec
    from cnstrain.policy import card_settings

    card = card_settings(Path(spec.policy))  # how the exported policy is meant to run
    opts.setdefault("arrive", card.arrive)  # its own threshold (0 without a card)
    for key, value in card.unsure_options().items():  # the card's, where not given
        opts.setdefault(key, value)
    if card.adaptive_gain is not None:
        opts.setdefault("adaptive_gain", card.adaptive_gain)
    if opts.get("kalman") is None and card.kalman is not None:
        opts["kalman"] = True
    if opts.get("kalman") and card.kalman is not None:
        opts.setdefault("kalman_q", card.kalman[0])
        opts.setdefault("kalman_r", card.kalman[1])
    return make_spec(policy, **opts)


def build_policy(spec: PolicySpec):
    """Instantiate the policy a spec names (in the worker that runs it)."""
    if spec.policy == "pbvs-oracle":
        from cnsdata.control.policy import PBVSOracle

        policy = PBVSOracle()
    elif spec.policy == "hybrid-oracle":
        from .oracles import HybridOracle

        policy = HybridOracle()
    elif spec.policy == "canonical-oracle":
        from .oracles import CanonicalOracle

        policy = CanonicalOracle(aware=spec.focal_aware)
    elif spec.policy in BASELINES:
        policy = BASELINES[spec.policy]()
    elif spec.policy in LEARNED_BASELINES:
        import torch

        from .learned import build_learned_baseline

        torch.set_num_threads(max(1, spec.torch_threads))
        policy = build_learned_baseline(spec.policy)
    else:
        import torch

        from cnstrain.policy import NeuralPolicy

        torch.set_num_threads(max(1, spec.torch_threads))
        policy = NeuralPolicy.from_checkpoint(spec.policy, hybrid=spec.hybrid, focal_aware=spec.focal_aware,
                                              device=spec.device, arrive=spec.arrive,
                                              unsure_confidence=spec.unsure_confidence, unsure_steps=spec.unsure_steps,
                                              unsure_after=spec.unsure_after,
                                              adaptive_gain=spec.adaptive_gain)
    if spec.kalman:
        from .smoothing import KalmanSmoothed

        policy = KalmanSmoothed(policy, spec.dt, spec.kalman_q, spec.kalman_r)
    return policy
