"""The typed TOML loader: unknown keys, wrong types and ranges name the key and the file."""

from dataclasses import dataclass, field
from typing import Literal

import pytest

from cnsdata.config import (SET_HELP, apply_override, apply_overrides, deep_merge, from_dict, parse_override, read_toml,
                            recipe_hash, to_dict)
from cnsdata.errors import ConfigError, UserError


@dataclass(frozen=True)
class Inner:
    size: tuple[float, float] = (0.1, 0.2)
    names: tuple[str, ...] = ()

    def __post_init__(self):
        if not 0 < self.size[0] <= self.size[1]:
            raise ValueError(f"size must be 0 < lo <= hi, got {self.size}")


@dataclass(frozen=True)
class Outer:
    steps: int = 10
    lr: float = 1e-3
    mode: Literal["a", "b"] = "a"
    flag: bool = False
    path: str | None = None
    inner: Inner = field(default_factory=Inner)


def test_round_trip_and_hash():
    r = from_dict(Outer, {"steps": 5, "lr": 1, "inner": {"size": [0.2, 0.3], "names": ["x"]}}, "r.toml")
    assert r.lr == 1.0 and isinstance(r.lr, float) and r.inner.size == (0.2, 0.3)
    assert from_dict(Outer, to_dict(r)) == r
    assert recipe_hash(r) == recipe_hash(from_dict(Outer, to_dict(r)))
    assert recipe_hash(r) != recipe_hash(Outer())


@pytest.mark.parametrize(
    "data, words",
    [
        ({"stpes": 3}, ["unknown key 'stpes'"]),
        ({"inner": {"sise": [1, 2]}}, ["unknown key 'inner.sise'"]),
        ({"steps": "3"}, ["'steps'", "integer"]),
        ({"steps": True}, ["'steps'", "integer"]),
        ({"mode": "c"}, ["'mode'", "one of"]),
        ({"inner": {"size": [0.3]}}, ["'inner.size'", "2 values"]),
        ({"inner": {"size": [0.3, 0.1]}}, ["inner", "size must be"]),
        ({"flag": 1}, ["'flag'", "true or false"]),
    ],
)
def test_errors_name_the_key_and_the_file(data, words):
    with pytest.raises(ConfigError) as exc:
        from_dict(Outer, data, "recipes/x.toml")
    msg = str(exc.value)
    assert msg.startswith("recipes/x.toml: ")
    for w in words:
        assert w in msg
    assert "\n" not in msg


def test_read_toml_errors(tmp_path):
    with pytest.raises(UserError, match="no such recipe file"):
        read_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = [1,\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        read_toml(bad)


def test_overrides_and_merge():
    data = {"inner": {"size": [0.1, 0.2]}}
    for text in ["steps=7", "inner.names=['a','b']", "mode=b", "path=runs/x"]:
        apply_override(data, *parse_override(text))
    r = from_dict(Outer, data)
    assert (r.steps, r.inner.names, r.mode, r.path) == (7, ("a", "b"), "b", "runs/x")
    assert deep_merge({"a": {"x": 1, "y": 2}, "b": 1}, {"a": {"y": 3}}) == {"a": {"x": 1, "y": 3}, "b": 1}


ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]

RECIPE_COMMANDS = {  # every command that reads a recipe, and a recipe it takes
    ("cnsdata", "generate"): ["recipes/data/tiny.toml", "--out", "x"],
    ("cnsdata", "preview"): ["recipes/data/tiny.toml", "--out", "x.png"],
    ("cnsdata", "dagger"): ["--run", "r", "--out", "x"],
    ("cnstrain", "fit"): ["recipes/train/tiny-P.toml"],
    ("cnstrain", "val"): ["recipes/train/tiny-P.toml", "w"],
    ("cnstrain", "ablate"): ["recipes/ablations/tiny-S-P-M.toml", "--out", "x"],
    ("cnstrain", "eval"): ["--bench", "recipes/bench/sim-v1-default.toml"],
}


@pytest.mark.parametrize("prog,command", sorted(RECIPE_COMMANDS))
def test_every_recipe_command_takes_set(prog, command):
    """One flag, from one function: repeatable ``--set KEY=VALUE`` into ``args.set``."""
    import importlib

    from cnsdata.cli import build_parser

    cli = importlib.import_module(f"{prog}.cli")
    parser, modules = build_parser(prog, "0", [c for c in cli.COMMANDS if c[0] == command])
    module, sub = modules[command]
    importlib.import_module(module).configure_parser(sub)
    args = parser.parse_args([command, *RECIPE_COMMANDS[prog, command], "--set", "a.b=1", "--set", "c='x y'"])
    assert args.set == ["a.b=1", "c='x y'"]
    flag = next(a for a in sub._actions if "--set" in a.option_strings)
    assert flag.help == SET_HELP


def test_every_recipe_loader_applies_sets():
    from cnsdata.dataset.dagger import load_dagger_recipe
    from cnsdata.dataset.recipe import load_data_recipe
    from cnstrain.ablate import load_ablation
    from cnstrain.evaluate.bench import load_bench_recipe
    from cnstrain.recipe import load_train_recipe

    data = load_data_recipe(ROOT / "recipes/data/tiny.toml", {"output": {"num_shards": 3}}, ["seed=41", "output.samples_per_shard=4"])
    assert (data.seed, data.output.num_shards, data.output.samples_per_shard) == (41, 3, 4)
    recipe, settings = load_dagger_recipe(ROOT / "recipes/data/tiny-dagger.toml", ["dagger.gain=0.25", "seed=9"])
    assert (settings.gain, recipe.seed) == (0.25, 9)
    assert load_train_recipe(ROOT / "recipes/train/tiny-P.toml", ["train.steps=30"]).train.steps == 30
    assert load_bench_recipe(ROOT / "recipes/bench/sim-v1-default.toml", ["episodes=2"]).episodes == 2
    assert load_ablation(ROOT / "recipes/ablations/tiny-S-P-M.toml", ["seeds=[5]"]).seeds == (5,)
    with pytest.raises(UserError, match="not of the form"):
        load_train_recipe(ROOT / "recipes/train/tiny-P.toml", ["train.steps"])


def test_apply_overrides_in_order_in_place():
    data = {"a": {"x": 1}}
    assert apply_overrides(data, ["a.y=[1, 2]", "a.x=2", "b=plain text", "a.x=3"]) is data
    assert data == {"a": {"x": 3, "y": [1, 2]}, "b": "plain text"}
    with pytest.raises(UserError, match="'b' is not a table"):
        apply_overrides(data, ["b.c=1"])
