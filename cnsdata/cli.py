"""The ``cnsdata`` command line.

Each sub-command lives in the module of its pipeline stage, which provides
``configure_parser(parser)`` and ``run(args) -> int``. Modules are imported only when their
command runs, so ``cnsdata --help`` is fast and nothing here imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from . import __version__
from .errors import report_user_errors

# (command, module, one-line help), in pipeline order.
COMMANDS = [
    ("catalog", "cnsdata.sim.catalog", "ingest mesh folders into catalog manifests, list catalogs"),
    ("preview", "cnsdata.dataset.preview", "render a contact sheet of pairs from a data recipe"),
    ("generate", "cnsdata.dataset.generate", "build a dataset of MCAP shards from a data recipe"),
    ("validate", "cnsdata.dataset.validate", "check a dataset: manifest, shards, images, labels, splits"),
    ("inspect", "cnsdata.dataset.inspect", "summarise a dataset and draw its distributions"),
    ("export-usd", "cnsdata.interop.usd", "write a dataset scene as USD (meshes, lights, cameras)"),
    ("dagger", "cnsdata.dataset.dagger", "moved to cnstrain dagger (rolling out a policy needs torch)"),
]


def available_commands():
    return [(n, m, h) for n, m, h in COMMANDS if importlib.util.find_spec(m) is not None]


def build_parser(prog: str, version: str, commands, description: str = "") -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"{prog} {version}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, module, help_text in commands:
        p = sub.add_parser(name, help=help_text, description=help_text)
        modules[name] = (module, p)
    return parser, modules


def dispatch(prog: str, parser: argparse.ArgumentParser, modules: dict, argv) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Configure only the sub-parser that is used, so unrelated modules are never imported.
    if argv and argv[0] in modules:
        mod = importlib.import_module(modules[argv[0]][0])
        mod.configure_parser(modules[argv[0]][1])
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    mod = importlib.import_module(modules[args.command][0])
    return int(mod.run(args) or 0)


@report_user_errors("cnsdata")
def main(argv=None) -> int:
    from . import __doc__

    description = __doc__.split("\n\n")[0]  # the package's one-line summary, not its layer rule
    parser, modules = build_parser("cnsdata", __version__, available_commands(), description)
    return dispatch("cnsdata", parser, modules, argv)


if __name__ == "__main__":
    sys.exit(main())
