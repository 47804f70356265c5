"""Training recipes: one TOML file fully determines a run (``cnstrain fit RECIPE``).

Tables: ``[data]`` with ``[[data.sources]]``, ``[model]`` (cnstrain.model.ModelConfig),
``[loss]``, ``[optim]``, ``[schedule]``, ``[train]``, ``[dagger]``. ``extends = "other.toml"`` (relative to
the file) inherits another recipe, table by table; ``--set key.path=value`` overrides from the
command line. Unknown keys, wrong types and out-of-range values are errors naming the key and
the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

from cnsdata.config import apply_overrides, deep_merge, from_dict, optional_key, read_toml, recipe_hash, to_dict
from cnsdata.errors import ConfigError

from .model.config import ModelConfig

MAX_EXTENDS = 16


@dataclass(frozen=True)
class DataSource:
    """One dataset directory (holding dataset.json) and its share of each epoch."""

    path: str
    """Dataset directory, relative to the working directory (or absolute), or an object-store
    URL (``s3://bucket/prefix``; ``data.storage_options`` and the environment configure the
    client)."""
    weight: float = 1.0
    """Mixing weight: the share of an epoch's samples drawn from this source."""
    live: bool = False
    """Re-read the manifest while training (a DAgger dataset that grows)."""

    def __post_init__(self):
        if not self.path:
            raise ValueError("data.sources: path must not be empty")
        if not self.weight > 0:
            raise ValueError(f"data.sources: weight must be positive, got {self.weight}")


@dataclass(frozen=True)
class DataConfig:
    sources: tuple[DataSource, ...] = ()
    """The training data; validation uses the val split of the same sources."""
    workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""
    augment: bool = True
    """Colour jitter, noise and blur on training samples (seeded per sample; never on val)."""
    rescan_every: int = 0
    """Re-read live manifests every this many steps (0: at epoch boundaries only)."""
    epoch_samples: int = 0
    """Samples per epoch over all sources (0: the sources' size); with weights, each source
    contributes its share of this."""
    skip_corrupt: bool = False
    """Skip corrupt shards with a warning and a counter instead of stopping."""
    matches: bool = optional_key(False)
    """Compute each sample's ground-truth coarse correspondences from its stored depth (the
    datasets need ``output.store_depth``) and log the validation match accuracy; implied by
    ``loss.matching`` > 0."""
    storage_options: tuple[str, ...] = optional_key(())
    """``KEY=VALUE`` options of the object-store client for URL sources (and the DAgger
    output), as ``--storage-option`` takes them, e.g. ``["endpoint_url=http://host:8333"]``;
    credentials are better left to the environment or ``~/.aws``."""

    def __post_init__(self):
        for item in self.storage_options:
            if "=" not in item or not item.split("=", 1)[0].strip():
                raise ValueError(f"data.storage_options: {item!r} is not of the form KEY=VALUE")
        if not self.sources:
            raise ValueError("data.sources: at least one [[data.sources]] table is needed")
        if not 0 <= self.workers <= 64:
            raise ValueError(f"data.workers must be in [0, 64], got {self.workers}")
        if self.rescan_every < 0 or self.epoch_samples < 0:
            raise ValueError("data.rescan_every and data.epoch_samples must be >= 0")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms: the paper's velocity terms and the matching term."""

    norm: float = 1.0
    """L1 on the log-norm of the normalised velocity."""
    direction: float = 1.0
    """1 - cos between predicted and true velocity directions."""
    matching: float = 0.0
    """Cross-entropy of the score matrix at each seen current patch's true desired patch
    (ground truth from the stored depth; 0: off)."""
    matching_target: Literal["cell", "bilinear"] = optional_key("cell")
    """What the matching loss's cross-entropy is taken against: the one patch holding the
    true landing point ("cell"), or that point spread bilinearly over the four patch centres
    around it ("bilinear", keeps sub-patch position in S)."""
    refine: float = optional_key(0.0)
    """End-point error (patch units) of the refined matches (``model.refine``) at the seen
    patches whose coarse match is within one patch of the truth."""
    visibility: float = optional_key(0.0)
    """Binary cross-entropy of the predicted visibility of each current patch (``model.refine``)."""
    certainty: float = optional_key(0.0)
    """Binary cross-entropy of each refined match's certainty against "within the refiner's
    reach of the truth" (``model.match_certainty``)."""
    turn: float = optional_key(0.0)
    """Cross-entropy of the learned quarter-turn scores (``model.turn_head``) against soft
    targets from the pair's true in-plane rotation (cnstrain.model.align.turn_targets); while
    it trains, the search follows the true turn."""

    def __post_init__(self):
        for name in ("norm", "direction", "matching", "refine", "visibility", "certainty", "turn"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1000.0:
                raise ValueError(f"loss.{name} must be in [0, 1000], got {v}")
        if self.norm + self.direction + self.matching + self.refine + self.visibility + self.certainty + self.turn <= 0:
            raise ValueError("loss: at least one weight must be positive")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with decoupled weight decay, and gradient clipping."""

    lr: float = 3e-4
    weight_decay: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.95
    eps: float = 1e-8
    grad_clip: float = 1.0
    """Clip the global gradient norm to this (0: no clipping)."""

    def __post_init__(self):
        if not 0 < self.lr < 1:
            raise ValueError(f"optim.lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.weight_decay < 1:
            raise ValueError(f"optim.weight_decay must be in [0, 1), got {self.weight_decay}")
        if not (0 <= self.beta1 < 1 and 0 <= self.beta2 < 1):
            raise ValueError("optim.beta1 and optim.beta2 must be in [0, 1)")
        if self.grad_clip < 0:
            raise ValueError(f"optim.grad_clip must be >= 0, got {self.grad_clip}")


@dataclass(frozen=True)
class ScheduleConfig:
    """Linear warm-up, then cosine decay to ``min_lr_ratio * lr``: a pure function of the step."""

    warmup_steps: int = 100
    min_lr_ratio: float = 0.05

    def __post_init__(self):
        if self.warmup_steps < 0:
            raise ValueError(f"schedule.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"schedule.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    """Optimiser steps."""
    batch_size: int = 16
    """Samples per micro-batch (per process under DDP)."""
    grad_accum: int = 1
    """Micro-batches per optimiser step."""
    amp: Literal["off", "bf16", "fp16"] = "off"
    """Mixed precision: bf16 autocast (CPU or GPU), fp16 autocast with a grad scaler (CUDA only)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    """Seeds the weights' initialisation and the data order."""
    log_every: int = 10
    val_every: int = 100
    """Validation loss on the val split every this many steps (0: never)."""
    val_batches: int = 8
    checkpoint_every: int = 100
    keep_last: int = 3
    """Complete checkpoints kept besides the best one."""
    threads: int = 0
    """torch intra-op threads (0: torch's default, or with DAgger collectors on the CPU the
    cores less one per collector). Bit-exact resumption needs the same value."""
    init_from: str = ""
    """Start from these weights instead of a fresh initialisation (fine-tuning): a run
    directory (its latest complete checkpoint), a checkpoint directory or a model.safetensors.
    Read once, when the run starts; a resume continues from the run's own checkpoints."""
    init_modules: tuple[str, ...] = optional_key(())
    """Parts of the model taken from other weights after ``init_from``, as "module=source"
    (top-level modules of CNSNet: backbone, matcher, refiner, visibility, fine, fusion,
    controller; a source as for ``init_from``), e.g. ``["controller=runs/cpu-P-near-truth"]``.
    Modules that neither ``init_from`` nor these have (a refiner new to the model) keep their
    fresh initialisation; the run prints which."""
    freeze: tuple[str, ...] = optional_key(())
    """Top-level modules trained no further (no gradient, not in the optimiser), e.g.
    ``["backbone", "matcher"]`` while a refiner learns on their matches."""
    teacher_matches_steps: int = optional_key(0)
    """Teacher forcing of the matches: for the first this many steps the controller's score
    matrix is mixed with the ground truth, ``a S_true + (1 - a) S`` with ``a`` falling linearly
    from 1 at step 0 to 0 here (a pure function of the step, so resumption stays exact; needs
    ground-truth matches, i.e. depth in the data). The matching loss always trains the learned
    S, and validation never mixes. 0: off."""
    label_turns: bool = optional_key(False)
    """With ``model.align_passes``: the alignment starts from the quarter turn nearest each
    pair's true in-plane rotation (cnstrain.model.align.turns_from_labels) instead of searching
    the four: one coarse pass instead of four a step, and the matcher learns on the pairs as a
    closed loop that tracks the turn hands them over. Validation still searches."""
    derotate: bool = optional_key(False)
    """Roll each pair's desired camera by the quarter turn nearest its in-plane rotation before
    the network sees it (cnstrain.model.align.turn_desired: the desired image turned, the label
    and the ground-truth matches towards the rolled camera), in training and validation: the
    network learns the residual rotation that an aligning policy, which takes the quarter turn
    out itself (cnstrain.policy.NeuralPolicy), leaves it."""
    max_minutes: float = 0.0
    """Wall-clock budget of the training loop in minutes, summed over resumes (0: none). When
    it is spent the run checkpoints and stops before ``steps``; the schedule still follows
    ``steps``. A budget makes the stopping step depend on the machine, so such a run is not
    reproducible step for step."""
    checkpoint_store: str = optional_key("")
    """An object-store URL (``s3://bucket/runs/NAME``) that every checkpoint is also uploaded
    to; a run whose run directory has no newer checkpoint (another node, a lost disk) resumes
    from the store's latest (cnstrain/checkpoint.py). Client options: ``data.storage_options``.
    Empty: checkpoints stay local."""

    def __post_init__(self):
        if self.checkpoint_store and "://" not in self.checkpoint_store:
            raise ValueError(f"train.checkpoint_store must be an object-store URL (s3://bucket/prefix), got {self.checkpoint_store!r}")
        if self.max_minutes < 0:
            raise ValueError(f"train.max_minutes must be >= 0, got {self.max_minutes}")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "checkpoint_every", "keep_last", "val_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be at least 1, got {getattr(self, name)}")
        if self.teacher_matches_steps < 0:
            raise ValueError(f"train.teacher_matches_steps must be >= 0, got {self.teacher_matches_steps}")
        if not isinstance(self.label_turns, bool):
            raise ValueError(f"train.label_turns must be true or false, got {self.label_turns!r}")
        if not isinstance(self.derotate, bool):
            raise ValueError(f"train.derotate must be true or false, got {self.derotate!r}")
        if self.val_every < 0 or self.seed < 0 or self.threads < 0:
            raise ValueError("train.val_every, train.seed and train.threads must be >= 0")


@dataclass(frozen=True)
class DaggerConfig:
    """Collector processes started beside the trainer (the paper's second sampling process):
    whether, and the ``cnstrain dagger`` command line they run
    (:func:`cnstrain.train.collectors.collector_command`). How they roll out (beta schedule,
    episode length, gain, thresholds) is the ``[dagger]`` table of the data recipe named here,
    :class:`cnsdata.dataset.dagger.DaggerSettings`; the two tables share no field."""

    enabled: bool = False
    out: str = ""
    """DAgger dataset directory (also list it in [[data.sources]] with live = true)."""
    recipe: str = ""
    """Data recipe the episodes are drawn from (scenes, poses, camera)."""
    workers: int = 1
    episodes: int = 0
    """Episodes per collector before it stops (0: until the trainer ends)."""

    def __post_init__(self):
        if self.enabled and not (self.out and self.recipe):
            raise ValueError("dagger: enabled needs out and recipe")
        if self.workers < 1:
            raise ValueError(f"dagger.workers must be at least 1, got {self.workers}")


MODEL_MODULES = ("backbone", "matcher", "fine", "fusion", "controller")
"""Top-level modules of every CNSNet (what ``train.freeze`` and ``train.init_modules`` name)."""
REFINE_MODULES = ("refiner", "visibility")
"""Those a ``model.refine`` network adds."""


@dataclass(frozen=True)
class TrainRecipe:
    name: str = "run"
    data: DataConfig = field(default_factory=lambda: DataConfig(sources=(DataSource("data/tiny"),)))
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = optional_key(LossConfig())
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)

    def __post_init__(self):
        if self.schedule.warmup_steps > self.train.steps:
            raise ValueError(f"schedule.warmup_steps ({self.schedule.warmup_steps}) exceeds train.steps ({self.train.steps})")
        modules = (MODEL_MODULES + (REFINE_MODULES if self.model.refine else ())
                   + (("certainty",) if self.model.match_certainty else ())
                   + (("turn_head",) if self.model.turn_head else ()))
        named = list(self.train.freeze)
        for entry in self.train.init_modules:
            name, sep, source = entry.partition("=")
            if not sep or not source.strip():
                raise ValueError(f"train.init_modules: expected 'module=source', got {entry!r}")
            named.append(name.strip())
        for name in named:
            if name not in modules:
                raise ValueError(f"train.freeze / train.init_modules: {name!r} is not a module of this model ({', '.join(modules)})")
        if (self.loss.refine > 0 or self.loss.visibility > 0) and not self.model.refine:
            raise ValueError("loss.refine and loss.visibility need model.refine = true")
        if self.train.label_turns and not self.model.align_passes:
            raise ValueError("train.label_turns needs model.align_passes >= 1")
        if self.loss.turn > 0 and not self.model.turn_head:
            raise ValueError("loss.turn needs model.turn_head = true")
        if self.loss.certainty > 0 and not self.model.match_certainty:
            raise ValueError("loss.certainty needs model.match_certainty = true")

    @property
    def matches(self) -> bool:
        """Whether batches carry ground-truth matches (the loss or the metrics need them)."""
        return (self.loss.matching > 0 or self.data.matches or self.model.matches_from == "truth"
                or self.train.teacher_matches_steps > 0 or self.loss.refine > 0 or self.loss.visibility > 0
                or self.loss.certainty > 0)

    @property
    def hash(self) -> str:
        return recipe_hash(self)

    def to_dict(self) -> dict:
        return to_dict(self)


def _read_with_extends(path: Path, depth: int = 0) -> dict:
    data = read_toml(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError("key 'extends': expected a path string", path)
    if depth >= MAX_EXTENDS:
        raise ConfigError(f"'extends' nests deeper than {MAX_EXTENDS} (a cycle?)", path)
    parent_path = (path.parent / parent).resolve()
    if not parent_path.is_file():
        raise ConfigError(f"extends {parent!r}: no such recipe file", path)
    return deep_merge(_read_with_extends(parent_path, depth + 1), data)


def load_train_recipe(path: str | Path, sets: Sequence[str] = ()) -> TrainRecipe:
    """Read a training recipe, following ``extends`` and applying ``key.path=value``
    overrides (``sets``, as ``--set`` gives them)."""
    path = Path(path)
    return from_dict(TrainRecipe, apply_overrides(_read_with_extends(path), sets), path)


def recipe_from_dict(d: dict, source: str = "recipe.json") -> TrainRecipe:
    return from_dict(TrainRecipe, d, source)


def recipe_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two recipe dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += recipe_differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out
