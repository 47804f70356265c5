"""The packages: cnsdata runs without torch (every module imports, with torch and cnstrain made
unimportable, and none names them even inside a function); both commands answer --help with
their commands."""

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

BLOCK = textwrap.dedent("""
    import importlib.abc, sys

    class Blocked(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "cnstrain"):
                raise ImportError(f"{name} is blocked: cnsdata must run without torch and cnstrain")
            return None

    sys.meta_path.insert(0, Blocked())
""")
"""Makes ``torch`` and ``cnstrain`` unimportable in the Python that runs it."""

IMPORT_ALL = textwrap.dedent("""
    import importlib, pkgutil
    import cnsdata

    # __main__ is the command line itself (importing it runs it); cli covers its imports.
    names = sorted(m.name for m in pkgutil.walk_packages(cnsdata.__path__, "cnsdata.")
                   if not m.name.endswith(".__main__"))
    for name in names:
        importlib.import_module(name)
    assert not [m for m in sys.modules if m.split(".")[0] in ("torch", "cnstrain")]
""")

NO_TORCH = BLOCK + IMPORT_ALL + textwrap.dedent("""
    from cnsdata.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def run_blocked(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK + textwrap.dedent(code), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_every_cnsdata_module_imports_without_torch_or_cnstrain():
    out = run_blocked(IMPORT_ALL + 'print("modules", len(names))')
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split("modules")[-1]) > 20, out.stdout[-2000:]  # the walk found the package's modules


def test_the_blocker_blocks():
    out = run_blocked("import cnstrain")
    assert out.returncode != 0 and "blocked" in out.stderr


def test_no_cnsdata_source_imports_torch_or_cnstrain_even_inside_a_function():
    found = []
    for path in sorted((ROOT / "cnsdata").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                mods = [node.module or ""]
            else:
                continue
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {m}" for m in mods
                      if m.split(".")[0] in ("torch", "cnstrain")]
    assert not found, found


LAYERS = {"base": 0, "geometry": 1, "sim": 2, "control": 2, "dataset": 3, "interop": 4, "cli": 5}
"""cnsdata's layers (its __init__ docstring states the rule): a module imports only from its own
layer and lower ones; sim and control share a rank and never import each other."""

BASE = {"__init__", "__version__", "__doc__", "errors", "fileio", "config", "png", "storage", "objectcache"}


def _layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in BASE:
        return "base"
    if parts[1] in ("cli", "__main__"):
        return "cli"
    assert parts[1] in LAYERS, f"{module}: a module outside every layer"
    return parts[1]


def test_cnsdata_layers_import_downwards_only():
    bad = []
    for path in sorted((ROOT / "cnsdata").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        package = ".".join(rel.parts[:-1])
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                targets = [".".join(base + ([node.module] if node.module else []))]
                if not node.module:  # from . import x: x may be a module
                    targets = [f"{targets[0]}.{a.name}" for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                targets = [node.module or ""]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for target in targets:
                if target.split(".")[0] != "cnsdata":
                    continue
                me, it = _layer(module), _layer(target)
                if LAYERS[it] > LAYERS[me] or (LAYERS[it] == LAYERS[me] and it != me and me != "base"):
                    bad.append(f"{rel}.py:{node.lineno} ({me}) imports {target} ({it})")
    assert not bad, "\n".join(bad)


def test_cli_commands_name_modules_that_exist():
    from cnsdata.cli import COMMANDS, available_commands

    assert available_commands() == COMMANDS


def test_cnsdata_dagger_points_at_the_cnstrain_command_in_one_line(tmp_path):
    out = run_blocked("from cnsdata.cli import main\nsys.exit(main(sys.argv[1:]))\n",
                      "dagger", "--run", str(tmp_path), "--out", str(tmp_path / "dg"))
    assert out.returncode == 2, out.stderr[-3000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cnstrain dagger" in lines[0], out.stderr


def test_cnsdata_imports_and_runs_without_torch(tmp_path):
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "generate", str(ROOT / "recipes/data/tiny.toml"), "--out", str(tmp_path / "d"),
                        "--no-progress", "--set", "output.num_shards=1", "--set", "output.samples_per_shard=4"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "d" / "dataset.json").exists()


def test_help_lists_the_sub_commands():
    for prog, names in (("cnsdata", ["catalog", "generate", "validate", "inspect", "export-usd", "dagger", "preview"]),
                        ("cnstrain", ["fit", "ablate", "eval", "dagger", "val", "export", "chain"])):
        r = subprocess.run([sys.executable, "-m", prog, "--help"], capture_output=True, text=True)
        assert r.returncode == 0
        for n in names:
            assert n in r.stdout, (prog, n)



def _imported_modules(path: Path) -> set[str]:
    """The modules a file imports (relative ones as written, e.g. ".loader"), at any depth."""
    import ast

    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            names.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_loader_modules_import_in_one_direction():
    """loader.py (the stream) uses reader.py (a worker's reading), which imports nothing of
    the loader and reads no private name of the stream: the stream hands it a StreamView."""
    data = ROOT / "cnstrain" / "data"
    assert ".reader" in _imported_modules(data / "loader.py")
    reader = _imported_modules(data / "reader.py")
    assert not {".loader", "cnstrain.data.loader"} & reader
    assert "._corrupt_seen" not in (data / "reader.py").read_text()
