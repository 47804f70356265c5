"""Chain recipes: the steps that make a policy, in order, in one TOML file.

::

    name = "tiny"                                # state folder: runs/chains/NAME (default: the file's stem)
    description = "what the chain makes"

    [[steps]]
    generate = "recipes/data/tiny.toml"          # cnsdata generate RECIPE --out OUT [--workers N] [--set k=v ...]
    out = "data/tiny"

    [[steps]]
    fit = "recipes/train/tiny-P.toml"            # cnstrain fit RECIPE [--run-dir DIR] [--set k=v ...]
    set = ["train.steps=20"]

A step is one table of ``[[steps]]``; the key that names its command (``generate``, ``fit``,
``dagger``, ``export``, ``eval``) holds the command's positional argument, the other keys are
the command's options under their own names (``run_dir`` for ``--run-dir``). Paths are as typed
at the repository root, like the commands' own. Steps are numbered from 1, as the runner's
progress lines number them: an unknown key of the third step is ``steps[3].key``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

from cnsdata.config import from_dict, read_toml
from cnsdata.errors import ConfigError


@dataclass(frozen=True)
class GenerateStep:
    """``cnsdata generate RECIPE --out OUT``: a dataset."""

    generate: str
    """Data recipe (TOML)."""
    out: str
    """Dataset directory."""
    workers: int = 1
    set: tuple[str, ...] = ()
    """``--set`` overrides of the recipe."""
    name: str = ""
    """The step's name in progress lines, logs and records (default: the kind and the output)."""


@dataclass(frozen=True)
class FitStep:
    """``cnstrain fit RECIPE``: a training stage."""

    fit: str
    """Training recipe (TOML)."""
    run_dir: str = ""
    """``--run-dir`` (default: runs/NAME of the recipe)."""
    set: tuple[str, ...] = ()
    name: str = ""


@dataclass(frozen=True)
class DaggerStep:
    """``cnstrain dagger --run RUN --out OUT --recipe RECIPE --episodes N``: a DAgger round."""

    dagger: str
    """The training run whose policy rolls out."""
    out: str
    """DAgger dataset directory."""
    recipe: str
    """Data recipe of the episodes (with its ``[dagger]`` table)."""
    episodes: int
    """Episodes per worker: a round has an end, so that the chain knows when it is complete."""
    workers: int = 1
    set: tuple[str, ...] = ()
    name: str = ""

    def __post_init__(self):
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("episodes and workers must be at least 1")


@dataclass(frozen=True)
class ExportStep:
    """``cnstrain export RUN --out OUT``: a policy folder with its card and model card."""

    export: str
    """Training run (or exported policy folder)."""
    out: str
    results: tuple[str, ...] = ()
    """``cnstrain eval`` folders of this policy (the card's closed-loop rows)."""
    baselines: tuple[str, ...] = ()
    """``cnstrain eval`` folders of the baselines it is compared with."""
    fp32: bool = False
    arrive: float = 0.0
    kalman: bool = False
    kalman_q: float = 1.0
    kalman_r: float = 1e-3
    unsure_confidence: float = 0.0
    """``--unsure-confidence``: the card's gate on the match confidence (0: none)."""
    unsure_steps: int = 10
    unsure_after: int = 0
    adaptive_gain: tuple[float, ...] = ()
    """``--adaptive-gain AT_ZERO KNEE [CONFIDENCE]``: the card's scaling of the command near the
    goal (empty: none)."""
    model: tuple[str, ...] = ()
    """``--model KEY=VALUE`` settings of how the network runs."""
    about: str = ""
    """What the policy is, for the model card."""
    limits: tuple[str, ...] = ()
    """Where it fails, for the model card (one item each)."""
    name: str = ""


@dataclass(frozen=True)
class EvalStep:
    """``cnstrain eval --policy POLICY --bench BENCH --out OUT``: a closed-loop evaluation."""

    eval: str
    """The policy: a baseline name, a run directory or an exported policy folder."""
    bench: str
    """Bench recipe (.toml) or manifest (.json)."""
    out: str
    episodes: Optional[int] = None
    max_steps: Optional[int] = None
    workers: int = 2
    kalman: Optional[bool] = None
    """``--kalman`` / ``--no-kalman`` (default: as the policy's card says)."""
    hybrid: bool = True
    """False: ``--no-hybrid``."""
    focal_aware: bool = True
    """False: ``--focal-unaware``."""
    arrive: Optional[float] = None
    label: str = ""
    set: tuple[str, ...] = ()
    """``--set`` overrides of a bench recipe."""
    name: str = ""


KINDS = {"generate": GenerateStep, "fit": FitStep, "dagger": DaggerStep, "export": ExportStep, "eval": EvalStep}
"""The key that names a step's command, and the step's table."""

StepSpec = Union[GenerateStep, FitStep, DaggerStep, ExportStep, EvalStep]


@dataclass(frozen=True)
class ChainRecipe:
    name: str
    description: str
    steps: tuple[StepSpec, ...]


def kind_of(spec: StepSpec) -> str:
    return next(k for k, cls in KINDS.items() if isinstance(spec, cls))


def load_chain_recipe(path: str | Path) -> ChainRecipe:
    """Read a chain recipe; an unknown key, a wrong type or a step without exactly one command
    is a :class:`ConfigError` naming the file and the key."""
    path = Path(path)
    data = read_toml(path)
    for key in data:
        if key not in ("name", "description", "steps"):
            raise ConfigError(f"unknown key '{key}' (known here: description, name, steps)", path)
    name, description = data.get("name", path.stem), data.get("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise ConfigError(f"key '{key}': expected a string, got {value!r}", path)
    if not name or "/" in name:
        raise ConfigError(f"key 'name': a folder name is needed, got {name!r}", path)
    tables = data.get("steps")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise ConfigError("key 'steps': expected one or more [[steps]] tables", path)
    steps = []
    for i, table in enumerate(tables, 1):
        kinds = [k for k in KINDS if k in table]
        if len(kinds) != 1:
            found = f" (it has {', '.join(kinds)})" if kinds else ""
            raise ConfigError(f"steps[{i}]: one of the keys {', '.join(KINDS)} names the step's command{found}", path)
        steps.append(from_dict(KINDS[kinds[0]], table, path, prefix=f"steps[{i}]."))
    return ChainRecipe(name, description, tuple(steps))
