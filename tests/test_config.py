"""The typed TOML loader: unknown keys, wrong types and ranges name the key and the file."""

from dataclasses import dataclass, field
from typing import Literal

import pytest

from cnsdata.config import apply_override, deep_merge, from_dict, parse_override, read_toml, recipe_hash, to_dict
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
