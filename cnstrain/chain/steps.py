"""What the runner knows of each step: its command line, what it writes and reads, the hash of
the recipe it runs, and when its output is complete by the command's own account.

Each kind is one function ``_KIND(spec, where) -> dict`` of the Step's fields; nothing here runs a
command.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cnsdata.errors import ConfigError, UserError

from .recipe import ChainRecipe, DaggerStep, EvalStep, ExportStep, FitStep, GenerateStep, StepSpec, kind_of


@dataclass(frozen=True)
class Step:
    number: int
    name: str
    kind: str
    argv: tuple[str, ...]
    """The ordinary command, as a user types it (``cnstrain fit ...``)."""
    output: str
    """What the step writes: a dataset, run, policy or results folder."""
    recipe: str | None
    """The recipe file it runs (generate, fit, dagger; eval's bench)."""
    inputs: tuple[str, ...]
    """Paths it reads besides its recipe: earlier steps' outputs, or files on disk."""
    recipe_hash: str | None
    """The hash of the resolved recipe it runs (extends followed, ``set`` applied)."""
    resumes: bool
    """Whether the command continues into an existing output (generate, fit, dagger) rather
    than writing it anew (export, eval)."""
    complete: Callable[[], bool]
    """Whether the output is complete by the command's own account."""


def norm(path: str) -> str:
    return os.path.normpath(path)


def within(path: str, folder: str) -> bool:
    """Whether ``path`` is ``folder`` or inside it."""
    p, f = norm(path), norm(folder)
    return p == f or p.startswith(f.rstrip(os.sep) + os.sep)


def _sets(sets) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


# ------------------------------------------------------------------------------ completeness


def dataset_complete(out: str, recipe_hash: str) -> bool:
    """cnsdata generate's own rule: every planned shard is in the manifest, built from this recipe."""
    from cnsdata.dataset.manifest import read_manifest

    try:
        m = read_manifest(out)
    except UserError:
        return False
    return m.complete and m.recipe_hash == recipe_hash


def dagger_complete(out: str, recipe_hash: str, workers: int, episodes: int) -> bool:
    """Each worker has written its episodes (what ``cnstrain dagger --episodes`` stops at)."""
    from cnsdata.dataset.manifest import read_manifest

    try:
        m = read_manifest(out)
    except UserError:
        return False
    done = [sum(s.extra.get("episodes", 0) for s in m.shards if s.extra.get("worker") == w) for w in range(workers)]
    return m.recipe_hash == recipe_hash and all(n >= episodes for n in done)


def run_complete(run_dir: str, recipe) -> bool:
    """cnstrain fit's own rule: the run was started with this recipe and its latest complete
    checkpoint is at ``train.steps`` (or its wall-clock budget is spent)."""
    from cnstrain.checkpoint import latest_checkpoint, step_of

    rj = Path(run_dir) / "recipe.json"
    ckpt = latest_checkpoint(run_dir)
    if not rj.is_file() or ckpt is None or json.loads(rj.read_text()) != recipe.to_dict():
        return False
    if step_of(ckpt) >= recipe.train.steps:
        return True
    state = json.loads((ckpt / "trainer.json").read_text())
    budget = recipe.train.max_minutes * 60.0
    return bool(budget) and state.get("train_seconds", 0.0) >= budget


def files_complete(out: str, names: tuple[str, ...]) -> bool:
    return all((Path(out) / n).is_file() for n in names)


# ------------------------------------------------------------------------------ the kinds


@dataclass(frozen=True)
class _Where:
    """The step being built: its number and the chain file, for error messages."""

    number: int
    chain_path: Path

    def file(self, key: str, value: str) -> str:
        if not Path(value).is_file():
            raise ConfigError(f"steps[{self.number}].{key}: no such file {value!r} (paths are as typed at the "
                              "repository root)", self.chain_path)
        return value


def _generate(s: GenerateStep, at: _Where) -> dict:
    from cnsdata.dataset.recipe import load_data_recipe

    h = load_data_recipe(at.file("generate", s.generate), s.set).hash
    argv = ["cnsdata", "generate", s.generate, "--out", s.out, "--workers", str(s.workers), *_sets(s.set), "--no-progress"]
    return dict(argv=argv, output=s.out, inputs=[], recipe=s.generate, recipe_hash=h, resumes=True,
                complete=lambda: dataset_complete(s.out, h))


def _fit(s: FitStep, at: _Where) -> dict:
    from cnstrain.recipe import load_train_recipe

    recipe = load_train_recipe(at.file("fit", s.fit), s.set)
    run_dir = s.run_dir or str(Path("runs") / recipe.name)
    d = recipe.dagger
    inputs = [src.path for src in recipe.data.sources if not (d.enabled and norm(src.path) == norm(d.out))]
    inputs += [recipe.train.init_from] if recipe.train.init_from else []
    inputs += [entry.partition("=")[2].strip() for entry in recipe.train.init_modules]
    inputs += [d.recipe] if d.enabled else []
    argv = ["cnstrain", "fit", s.fit, *(["--run-dir", s.run_dir] if s.run_dir else []), *_sets(s.set), "--no-progress"]
    return dict(argv=argv, output=run_dir, inputs=inputs, recipe=s.fit, recipe_hash=recipe.hash, resumes=True,
                complete=lambda: run_complete(run_dir, recipe))


def _dagger(s: DaggerStep, at: _Where) -> dict:
    from cnsdata.config import recipe_hash
    from cnsdata.dataset.dagger import dagger_manifest_recipe, load_dagger_recipe

    h = recipe_hash(dagger_manifest_recipe(*load_dagger_recipe(at.file("recipe", s.recipe), s.set)))
    argv = ["cnstrain", "dagger", "--run", s.dagger, "--out", s.out, "--recipe", s.recipe, "--workers", str(s.workers),
            "--episodes", str(s.episodes), *_sets(s.set)]
    return dict(argv=argv, output=s.out, inputs=[s.dagger], recipe=s.recipe, recipe_hash=h, resumes=True,
                complete=lambda: dagger_complete(s.out, h, s.workers, s.episodes))


EXPORT_FILES = ("model.safetensors", "recipe.json", "card.json", "README.md")


def _export(s: ExportStep, at: _Where) -> dict:
    argv = ["cnstrain", "export", s.export, "--out", s.out]
    argv += ["--results", *s.results] if s.results else []
    argv += ["--baselines", *s.baselines] if s.baselines else []
    argv += ["--fp32"] if s.fp32 else []
    argv += ["--arrive", repr(s.arrive)] if s.arrive else []
    argv += ["--kalman"] if s.kalman else []
    argv += ["--kalman-q", repr(s.kalman_q)] if s.kalman and s.kalman_q != 1.0 else []
    argv += ["--kalman-r", repr(s.kalman_r)] if s.kalman and s.kalman_r != 1e-3 else []
    if s.unsure_confidence:
        argv += ["--unsure-confidence", repr(s.unsure_confidence), "--unsure-steps", str(s.unsure_steps),
                 "--unsure-after", str(s.unsure_after)]
    if s.adaptive_gain:
        argv += ["--adaptive-gain", *(repr(float(x)) for x in s.adaptive_gain)]
    argv += [a for m in s.model for a in ("--model", m)]
    argv += ["--about", s.about] if s.about else []
    argv += [a for lim in s.limits for a in ("--limit", lim)]
    rel = os.path.relpath(at.chain_path)  # the card names the chain that makes the policy, as typed from here
    argv += ["--chain", rel if not rel.startswith("..") else os.path.abspath(at.chain_path)]
    return dict(argv=argv, output=s.out, inputs=[s.export, *s.results, *s.baselines], recipe=None, recipe_hash=None,
                resumes=False, complete=lambda: files_complete(s.out, EXPORT_FILES))


def _eval(s: EvalStep, at: _Where) -> dict:
    from cnstrain.evaluate.bench import load_bench_recipe
    from cnstrain.evaluate.policies import NAMES

    at.file("bench", s.bench)
    h = load_bench_recipe(s.bench, s.set).hash if s.bench.endswith(".toml") else None
    argv = ["cnstrain", "eval", "--policy", s.eval, "--bench", s.bench, "--out", s.out, "--workers", str(s.workers)]
    argv += ["--episodes", str(s.episodes)] if s.episodes is not None else []
    argv += ["--max-steps", str(s.max_steps)] if s.max_steps is not None else []
    argv += [] if s.kalman is None else ["--kalman" if s.kalman else "--no-kalman"]
    argv += [] if s.hybrid else ["--no-hybrid"]
    argv += [] if s.focal_aware else ["--focal-unaware"]
    argv += ["--arrive", repr(s.arrive)] if s.arrive is not None else []
    argv += ["--label", s.label] if s.label else []
    argv += [*_sets(s.set), "--no-progress"]
    inputs = ([] if s.eval in NAMES else [s.eval]) + ([] if h else [s.bench])
    return dict(argv=argv, output=s.out, inputs=inputs, recipe=s.bench, recipe_hash=h, resumes=False,
                complete=lambda: files_complete(s.out, ("results.json",)))


BUILDERS: dict[str, Callable[[StepSpec, _Where], dict]] = {
    "generate": _generate, "fit": _fit, "dagger": _dagger, "export": _export, "eval": _eval}


NAME = re.compile(r"[A-Za-z0-9._-]+")


def _default_name(kind: str, output: str) -> str:
    """``fit-cpu-P-near`` for runs/cpu-P-near, ``eval-sim-v1-near-shipped`` for results/sim-v1-near/shipped."""
    parts = Path(norm(output)).parts
    return "-".join([kind, *(parts[1:] if len(parts) > 1 else parts)])


def build_steps(chain: ChainRecipe, chain_path: str | Path) -> list[Step]:
    """The runner's steps of a chain recipe, each checked before anything runs: its recipe
    loads, every path it reads exists or is written by an earlier step, no two steps write the
    same output or share a name. A problem is a :class:`ConfigError` naming the chain file (or
    the step's recipe file, for a problem inside it)."""
    path = Path(chain_path)
    steps: list[Step] = []
    for i, spec in enumerate(chain.steps, 1):
        kind = kind_of(spec)
        try:
            fields = BUILDERS[kind](spec, _Where(i, path))
        except UserError as exc:  # in the step's own recipe: say which step reads it
            if exc.path == str(path):
                raise
            raise ConfigError(f"steps[{i}]: {exc}", path) from None
        output = fields["output"]
        name = spec.name or _default_name(kind, output)
        if not NAME.fullmatch(name):
            raise ConfigError(f"steps[{i}].name: letters, digits, '.', '_' and '-' only, got {name!r}", path)
        for other in steps:
            if norm(other.output) == norm(output):
                raise ConfigError(f"steps[{i}]: writes {output!r}, as steps[{other.number}] does", path)
            if other.name == name:
                raise ConfigError(f"steps[{i}]: its name {name!r} is steps[{other.number}]'s too; give it another", path)
        for p in fields["inputs"]:
            if not Path(p).exists() and not any(within(p, o.output) for o in steps):
                raise ConfigError(f"steps[{i}] reads {p!r}, which does not exist and no earlier step writes", path)
        steps.append(Step(i, name, kind, tuple(fields.pop("argv")), inputs=tuple(fields.pop("inputs")), **fields))
    return steps
