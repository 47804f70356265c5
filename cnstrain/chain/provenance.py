"""What each step of a chain made, as one digest a step, and where two runs of a chain part.

A step's key (:func:`cnstrain.chain.runner.step_key`) says what it was asked to do; its
**output digest** says what it made. Two runs of the same chain recipe (a reproduction on a
user's machine and the run that made a shipped policy) have equal keys at every step, so only
the output digests tell whether, and at which step, their results part:

- a dataset (generate, dagger): the sha256 of its shards' names, sample counts and file hashes,
  as its manifest lists them (not the manifest itself, which records the git revision and the
  package versions);
- a training run (fit): the tensors of its latest complete checkpoint (names, dtypes, shapes and
  bytes; not the file, whose header could be written in another order);
- an exported policy (export): the tensors of its ``model.safetensors``;
- an evaluation (eval): its episodes' outcomes as ``results.json`` lists them, without the
  wall-clock fields (``act_seconds``), which differ from run to run, and without the scene
  traits (``ground``, ``objects``), which the benchmark gives, not the run (and which results
  written before 2026-12-24 do not carry).

The runner records a step's digest when it finishes (``runs/chains/NAME/steps/STEP.json``);
``cnstrain export --chain`` copies the digests of the steps done so far into the card, so a
shipped policy carries those of the run that made it; ``cnstrain chain RECIPE --compare REF``
sets this checkout's outputs beside them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from cnsdata.errors import UserError

WALL_CLOCK_FIELDS = ("act_seconds",)
"""Episode fields of results.json that are timings, not outcomes."""
SCENE_FIELDS = ("ground", "objects")
"""Episode fields of results.json that describe the benchmark's scene, not the run's outcome."""
DIAGNOSTIC_FIELDS = ("speed_ratio",)
"""Episode fields of results.json added after digests were first recorded that summarise the
trajectory rather than its outcome: left out so that digests of older runs still compare."""


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def dataset_digest(folder: str | Path) -> str:
    """The shards of a dataset folder: name, samples and sha256 of each, in name order."""
    from cnsdata.dataset.manifest import read_manifest

    m = read_manifest(folder)
    return _sha(sorted([s.name, s.samples, s.sha256] for s in m.shards))


def weights_digest(path: str | Path) -> str:
    """A run's latest complete checkpoint, a checkpoint folder, a policy folder or a
    model.safetensors file: the sha256 of its tensors in name order."""
    import torch
    from safetensors import safe_open

    from cnstrain.checkpoint import model_file

    h = hashlib.sha256()
    with safe_open(str(model_file(path)), framework="pt") as f:
        for name in sorted(f.keys()):
            t = f.get_tensor(name).contiguous()
            h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
            h.update((t.view(torch.uint8) if t.numel() else t).numpy().tobytes())
    return h.hexdigest()


def results_digest(folder: str | Path) -> str:
    """An eval folder's episodes, their timings left out."""
    p = Path(folder) / "results.json"
    try:
        episodes = json.loads(p.read_text())["episodes"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"not a readable cnstrain eval results.json ({e})", p) from None
    return _sha([{k: v for k, v in ep.items() if k not in WALL_CLOCK_FIELDS + SCENE_FIELDS + DIAGNOSTIC_FIELDS} for ep in episodes])


DIGESTS = {"generate": dataset_digest, "dagger": dataset_digest, "fit": weights_digest, "export": weights_digest,
           "eval": results_digest}
COMPARES = {dataset_digest: "shards", weights_digest: "weights", results_digest: "episodes"}
"""What a digest compares, for the report."""


def output_digest(kind: str, output: str | Path) -> str | None:
    """The digest of a step's output as it is on disk; None where there is none to read."""
    try:
        return DIGESTS[kind](output)
    except (UserError, OSError):
        return None


# ------------------------------------------------------------------------------ comparing two runs


@dataclass(frozen=True)
class Reference:
    """What another run of a chain recorded of its steps."""

    digests: dict[str, str]
    """Output digest by step name."""
    source: str
    """What they were read from, for the report."""
    weights: dict[str, Path]
    """Steps whose weights are at hand (the export that wrote a policy folder given as the
    reference), so a difference can be measured, not only seen."""


def reference_digests(ref: str | Path) -> Reference:
    """The output digests another run of the chain recorded. ``ref``: a policy folder (or its
    card.json) exported by the chain, or a chain's state folder (``runs/chains/NAME`` of
    another checkout)."""
    p = Path(ref)
    card = p if p.is_file() else p / "card.json"
    if card.is_file():
        try:
            steps = (json.loads(card.read_text()).get("chain") or {}).get("steps", [])
        except (OSError, ValueError, AttributeError) as e:
            raise UserError(f"card.json is not readable JSON ({e})", card) from None
        found = {s["step"]: s["output_digest"] for s in steps if isinstance(s, dict) and s.get("output_digest")}
        # the export that wrote this folder: its weights are here, whatever the card recorded
        here, weights = card.resolve().parent, {}
        for s in steps:
            out = Path(s["out"]).parts if isinstance(s, dict) and s.get("kind") == "export" and s.get("out") else ()
            if out and here.parts[-len(out):] == out:
                found.setdefault(s["step"], weights_digest(here))
                weights[s["step"]] = here
        if not found:
            raise UserError("its card records no output digests (exported before they were recorded, or without --chain)",
                            card)
        return Reference(found, f"the card {card}", weights)
    if (p / "steps").is_dir():
        found = {}
        for rec in sorted((p / "steps").glob("*.json")):
            try:
                r = json.loads(rec.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(r, dict) and r.get("status") == "done" and r.get("output_digest"):
                found[rec.stem] = r["output_digest"]
        if not found:
            raise UserError("no finished step with an output digest in steps/", p)
        return Reference(found, f"the chain records in {p}", {})
    raise UserError("neither a policy folder with card.json nor a chain state folder (runs/chains/NAME)", p)


def weights_difference(mine: str | Path, theirs: str | Path) -> str:
    """How two sets of weights differ: how many elements, by how much at most."""
    from safetensors import safe_open

    from cnstrain.checkpoint import model_file

    with safe_open(str(model_file(mine)), framework="pt") as a, safe_open(str(model_file(theirs)), framework="pt") as b:
        if sorted(a.keys()) != sorted(b.keys()):
            return "other tensor names"
        n = total = 0
        worst = 0.0
        for name in a.keys():
            x, y = a.get_tensor(name), b.get_tensor(name)
            if x.shape != y.shape or x.dtype != y.dtype:
                return f"{name} has another shape or dtype"
            d = (x.double() - y.double()).abs()
            n, total = n + int((d > 0).sum()), total + d.numel()
            worst = max(worst, float(d.max()) if d.numel() else 0.0)
    return f"{n:,} of {total:,} elements ({100 * n / max(total, 1):.2g} %), by at most {worst:.2g}"


@dataclass(frozen=True)
class Row:
    number: int
    name: str
    kind: str
    mine: str | None
    theirs: str | None
    detail: str = ""
    """How differing weights differ, where both are at hand."""

    @property
    def verdict(self) -> str:
        if self.theirs is None:
            return "not recorded there"
        if self.mine is None:
            return "not made here"
        return "equal" if self.mine == self.theirs else "differs"


def compare(steps, ref: str | Path) -> tuple[list[Row], str]:
    """Each step's output digest here (read from the outputs on disk) beside the reference's."""
    reference = reference_digests(ref)
    rows = []
    for s in steps:
        mine, theirs = output_digest(s.kind, s.output), reference.digests.get(s.name)
        at_hand = reference.weights.get(s.name)
        detail = weights_difference(s.output, at_hand) if mine and theirs and mine != theirs and at_hand else ""
        rows.append(Row(s.number, s.name, s.kind, mine, theirs, detail))
    return rows, reference.source


def comparison_report(rows: list[Row], source: str) -> str:
    what = {kind: COMPARES[digest] for kind, digest in DIGESTS.items()}
    lines = [f"compared with {source}", "", "| # | step | compares | here | there | |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.number} | {r.name} | {what[r.kind]} | {(r.mine or '-')[:12]} | {(r.theirs or '-')[:12]} "
                     f"| {r.verdict}{f': {r.detail}' if r.detail else ''} |")
    differ = [r for r in rows if r.verdict == "differs"]
    equal = [r for r in rows if r.verdict == "equal"]
    lines.append("")
    if differ:
        first = differ[0]
        before = [r for r in equal if r.number < first.number]
        lines.append(f"the runs part at step {first.number} ({first.name}): its {what[first.kind]} differ"
                     + (f", after {len(before)} equal step{'s' * (len(before) != 1)}" if before else "")
                     + f"; {len(differ)} of {len(equal) + len(differ)} compared steps differ")
    elif equal:
        lines.append(f"all {len(equal)} compared steps are equal")
    else:
        lines.append("no step could be compared (nothing made here that the reference recorded)")
    return "\n".join(lines) + "\n"
