"""The packages: cnsdata runs without torch; both commands answer --help with their commands."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

NO_TORCH = """
import builtins, importlib, pkgutil, sys
real = builtins.__import__
def guard(name, *a, **k):
    if name == "torch" or name.startswith("torch."):
        raise ImportError("torch is not installed (simulated)")
    return real(name, *a, **k)
builtins.__import__ = guard
import cnsdata
for m in pkgutil.walk_packages(cnsdata.__path__, "cnsdata."):
    importlib.import_module(m.name)
from cnsdata.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_cnsdata_imports_and_runs_without_torch(tmp_path):
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "generate", str(ROOT / "recipes/data/tiny.toml"), "--out", str(tmp_path / "d"),
                        "--no-progress", "--set", "output.num_shards=1", "--set", "output.samples_per_shard=4"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "d" / "dataset.json").exists()


def test_help_lists_the_sub_commands():
    for prog, names in (("cnsdata", ["catalog", "generate", "validate", "inspect", "export-usd", "dagger", "preview"]),
                        ("cnstrain", ["fit", "ablate", "eval"])):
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
