"""``cnstrain chain RECIPE [--dry-run]``: the steps that make a policy, run in order.

A chain recipe (``recipes/chains/*.toml``, :mod:`cnstrain.chain.recipe`) lists the data builds,
training stages, DAgger rounds, exports and evaluations of a policy. Each step runs as its
ordinary command (:mod:`cnstrain.chain.steps` knows their command lines, outputs and
completeness), so each stays resumable and deterministic; :mod:`cnstrain.chain.runner` skips a
step whose output is complete for the same inputs (decided from the recipes' hashes and the
keys of the steps before it, not from timestamps), so the same command after an interruption
goes on where it stopped. One progress line a step with its wall time, a summary table at the
end (also ``runs/chains/NAME/summary.md``); a failing step stops the chain with one line
naming it and its log. Each finished step records a digest of what it made, which the exported
card carries, so ``--compare`` can tell where a reproduction parts from the run that made a
policy (:mod:`cnstrain.chain.provenance`). See docs/training.md, "Chains".
"""

from __future__ import annotations

from .recipe import ChainRecipe, load_chain_recipe
from .runner import Chain, run_chain
from .steps import Step, build_steps

__all__ = ["Chain", "ChainRecipe", "Step", "build_steps", "configure_parser", "load_chain_recipe", "run", "run_chain"]


def configure_parser(p) -> None:
    p.add_argument("recipe", help="chain recipe (TOML), e.g. recipes/chains/tiny.toml")
    p.add_argument("--dry-run", action="store_true", help="print the steps' commands (and which are done) without running")
    p.add_argument("--compare", metavar="REF", default=None,
                   help="run nothing: set what each step made here (its dataset's shards, run's weights, eval's "
                        "episodes) beside what another run of the chain made, as REF records it (a policy folder "
                        "the chain exported, or another checkout's runs/chains/NAME), and name the first step "
                        "where they part; exit 1 if any step differs")


def run(args) -> int:
    if args.compare:
        return compare_chain(args.recipe, args.compare)
    return run_chain(args.recipe, dry_run=args.dry_run)


def compare_chain(recipe, ref) -> int:
    from .provenance import compare, comparison_report

    rows, source = compare(Chain(recipe).steps, ref)
    print(f"cnstrain chain: {recipe} " + comparison_report(rows, source), end="")
    return 1 if any(r.verdict == "differs" for r in rows) else 0
