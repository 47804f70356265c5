"""cnsdata runs without torch (pyproject's promise): every cnsdata module imports, and its
``dagger`` command answers, in a Python where ``torch`` and ``cnstrain`` cannot be imported."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BLOCK = textwrap.dedent("""
    import importlib.abc, sys

    class Blocked(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "cnstrain"):
                raise ImportError(f"{name} is blocked: cnsdata must run without torch and cnstrain")
            return None

    sys.meta_path.insert(0, Blocked())
""")


def run_blocked(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK + textwrap.dedent(code)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_every_cnsdata_module_imports_without_torch_or_cnstrain():
    out = run_blocked("""
        import importlib, pkgutil
        import cnsdata

        # __main__ is the command line itself (importing it runs it); cli covers its imports.
        names = sorted(m.name for m in pkgutil.walk_packages(cnsdata.__path__, "cnsdata.")
                       if not m.name.endswith(".__main__"))
        for name in names:
            importlib.import_module(name)
        assert not [m for m in sys.modules if m.split(".")[0] in ("torch", "cnstrain")]
        print("modules", len(names))
    """)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split("modules")[-1]) > 20, out.stdout[-2000:]  # the walk found the package's modules


def test_the_blocker_blocks():
    out = run_blocked("import cnstrain")
    assert out.returncode != 0 and "blocked" in out.stderr


def test_cnsdata_dagger_points_at_the_cnstrain_command_in_one_line(tmp_path):
    out = run_blocked(f"""
        from cnsdata.cli import main
        sys.exit(main(["dagger", "--run", {str(tmp_path)!r}, "--out", {str(tmp_path / "dg")!r}]))
    """)
    assert out.returncode == 2, out.stderr[-3000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cnstrain dagger" in lines[0], out.stderr


def test_no_cnsdata_source_imports_torch_or_cnstrain_even_inside_a_function():
    import ast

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
