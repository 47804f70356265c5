"""The shipped recipes, damaged at random (a line deleted or repeated, a value of the wrong
type, broken TOML; one to three at once), through the loaders the commands use: each either loads or fails with
one line that names the file, never another exception or a traceback.

Seeded: the same mutations every run; a failure prints the seed's mutation to reproduce."""

import os
import random
import shutil
from pathlib import Path

import pytest

from cnsdata.dataset.dagger import load_dagger_recipe
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.errors import UserError
from cnstrain.ablate import load_ablation
from cnstrain.chain import build_steps, load_chain_recipe
from cnstrain.evaluate.bench import load_bench_recipe
from cnstrain.recipe import load_train_recipe

ROOT = Path(__file__).resolve().parents[2]
SEED = 20240611
MUTATIONS_PER_FILE = 4  # 58 recipes: about 230 mutations


def load_chain(path):
    """What ``cnstrain chain`` reads: the chain recipe and every step's own recipe. Its paths are
    as typed at the repository root."""
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        return build_steps(load_chain_recipe(path), path)
    finally:
        os.chdir(cwd)


LOADERS = {  # recipes/<folder>: the loaders of the commands that read them
    "data": (load_data_recipe, load_dagger_recipe),  # generate, preview; dagger
    "train": (load_train_recipe,),  # fit, val
    "experiments/data": (load_data_recipe, load_dagger_recipe),
    "experiments/train": (load_train_recipe,),
    "bench": (load_bench_recipe,),  # eval --bench, eval --build
    "ablations": (load_ablation,),  # ablate
    "chains": (load_chain,),  # chain
}

WRONG_VALUES = ['"text"', "1", "-3", "0", "0.5", "1e400", "nan", "-inf", "true", "[]", "[1, 2, 3]", '["a", 1]',
                "{ a = 1 }", "[[1, 2], [3]]", "1979-05-27", '""', "99999999999999999999"]
BREAKS = ["[", "]", "=", '"', "[[", "{", "= 1", "x", "\\", "'''", "\x00"]


def _mutate(text: str, rng: random.Random) -> tuple[str, str]:
    """One random damage of a recipe's text, and a description of it."""
    lines = text.splitlines()
    i = rng.randrange(len(lines))
    kind = rng.choice(["delete", "wrong-type", "wrong-type", "repeat", "break", "truncate", "rename-table"])
    if kind == "delete":
        del lines[i]
    elif kind == "wrong-type":
        assigns = [j for j, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
        i = rng.choice(assigns) if assigns else i
        key = lines[i].split("=", 1)[0] if "=" in lines[i] else "x "
        lines[i] = f"{key.rstrip()} = {rng.choice(WRONG_VALUES)}"
    elif kind == "repeat":
        lines.insert(i, lines[i])
    elif kind == "break":
        ln = lines[i]
        at = rng.randrange(len(ln) + 1)
        lines[i] = ln[:at] + rng.choice(BREAKS) + ln[at:]
    elif kind == "truncate":
        cut = rng.randrange(len(text))
        return text[:cut], f"{kind} at character {cut}"
    else:
        headers = [j for j, ln in enumerate(lines) if ln.startswith("[")]
        i = rng.choice(headers) if headers else i
        lines[i] = lines[i].replace("[", "[renamed_", 1) if lines[i].startswith("[") else "[renamed]"
    return "\n".join(lines) + "\n", f"{kind} at line {i + 1}"


def _cases():
    rng = random.Random(SEED)
    out = []
    for folder in sorted(LOADERS):
        for path in sorted((ROOT / "recipes" / folder).glob("*.toml")):
            for n in range(MUTATIONS_PER_FILE):
                out.append((folder, path.name, n, rng.getrandbits(32)))
    return out


CASES = _cases()


def test_enough_mutations():
    assert len(CASES) >= 100


@pytest.mark.parametrize("folder,name,n,seed", CASES, ids=[f"{c[0]}/{c[1]}#{c[2]}" for c in CASES])
def test_a_damaged_recipe_loads_or_is_one_line_naming_the_file(tmp_path, folder, name, n, seed):
    recipes = tmp_path / "recipes"
    shutil.copytree(ROOT / "recipes", recipes)  # train recipes extend their neighbours
    path = recipes / folder / name
    rng, text, whats = random.Random(seed), path.read_text(), []
    for _ in range(rng.randint(1, 3)):  # one to three damages at once
        text, w = _mutate(text if text.strip() else "\n", rng)
        whats.append(w)
    what = ", then ".join(whats)
    path.write_text(text)
    for load in LOADERS[folder]:
        try:
            load(path)
        except UserError as exc:
            msg = str(exc)
            assert "\n" not in msg, f"{what}: {load.__name__}: {msg!r}"
            assert str(path) in msg, f"{what}: {load.__name__}: {msg!r}"
        except Exception as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"{what}: {load.__name__} raised {type(exc).__name__}: {exc}")
