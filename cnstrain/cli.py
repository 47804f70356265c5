"""The ``cnstrain`` command line (same structure as ``cnsdata``'s)."""

from __future__ import annotations

import importlib.util
import sys

from cnsdata.cli import build_parser, dispatch
from cnsdata.errors import report_user_errors

from . import __version__

COMMANDS = [
    ("fit", "cnstrain.train", "train a policy from a recipe (resumes an existing run)"),
    ("ablate", "cnstrain.ablate", "run the S / P / M ablation over several seeds"),
    ("eval", "cnstrain.evaluate", "closed-loop servo benchmark of a policy in simulation"),
    ("val", "cnstrain.val", "a recipe's validation loss for saved weights"),
    ("export", "cnstrain.export", "a trained policy as a small folder: fp16 weights, recipe, card"),
    ("dagger", "cnstrain.dagger", "collect DAgger shards by rolling out a training run's policy"),
    ("chain", "cnstrain.chain", "run the steps that make a policy (data, stages, DAgger, export, evals), skipping done ones"),
]


@report_user_errors("cnstrain")
def main(argv=None) -> int:
    commands = [(n, m, h) for n, m, h in COMMANDS if importlib.util.find_spec(m) is not None]
    from . import __doc__ as description

    parser, modules = build_parser("cnstrain", __version__, commands, description)
    return dispatch("cnstrain", parser, modules, argv)


if __name__ == "__main__":
    sys.exit(main())
