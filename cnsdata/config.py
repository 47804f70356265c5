"""Typed TOML recipes: frozen dataclasses read from TOML with errors that name key and file.

Used by data recipes (cnsdata) and training recipes (cnstrain). A recipe class is a frozen
dataclass whose fields are plain types (bool, int, float, str, Literal[...], tuple[float,
float], tuple[str, ...], Optional[...]) or nested recipe classes. Field validation lives in
each class's ``__post_init__``, raising ``ValueError``; the loader turns it into a
:class:`~cnsdata.errors.ConfigError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Union, get_args, get_origin

from .errors import ConfigError, UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing or malformed file is a one-line user error."""
    path = Path(path)
    if not path.is_file():
        raise UserError("no such recipe file", path)
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path) from None
    except UnicodeDecodeError:
        raise ConfigError("not a text file", path) from None


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp, key: str, source) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key, source)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:  # Optional[X]: what X expects
            raise errors[0]
        raise ConfigError(f"key '{key}': expected {_type_name(tp)}, got {value!r}", source)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"key '{key}': must be one of {', '.join(map(repr, choices))}, got {value!r}", source)
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"key '{key}': expected a list, got {value!r}", source)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"key '{key}': expected a list of {len(args)} values, got {len(value)}", source)
        return tuple(_convert(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"key '{key}': expected a table, got {value!r}", source)
        return from_dict(tp, value, source, prefix=f"{key}.")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"key '{key}': expected true or false, got {value!r}", source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"key '{key}': expected an integer, got {value!r}", source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"key '{key}': expected a number, got {value!r}", source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"key '{key}': expected a string, got {value!r}", source)
        return value
    raise TypeError(f"unsupported recipe field type {tp!r} for key {key}")


def from_dict(cls, data: dict, source: str | Path | None = None, prefix: str = ""):
    """Build the frozen dataclass ``cls`` from a TOML table, checking keys, types and ranges."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown key '{prefix}{key}' (known here: {known})", source)
    kwargs = {name: _convert(data[name], hints[name], prefix + name, source) for name in fields if name in data}
    missing = [n for n, f in fields.items() if n not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"missing required key '{prefix}{missing[0]}'", source)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        msg = str(exc)
        raise ConfigError(f"{prefix.rstrip('.') + ': ' if prefix else ''}{msg}", source) from None


OMIT_AT_DEFAULT = "cnsv2.omit_at_default"
"""Field metadata key: the field is left out of :func:`to_dict` (and so of recipe hashes and
stored recipes) while it holds its default."""


def optional_key(default, **kwargs):
    """A recipe field added after datasets, runs and benchmark manifests were made with its
    class: while it holds ``default`` it is left out of :func:`to_dict`, so their stored recipes
    and hashes stay what they were (a committed manifest still rebuilds byte for byte)."""
    return dataclasses.field(default=default, metadata={OMIT_AT_DEFAULT: True}, **kwargs)


def to_dict(obj) -> dict:
    """Plain JSON/TOML-able dict of a recipe (tuples become lists); :func:`optional_key`
    fields at their default are left out."""

    def omitted(v, f) -> bool:
        return bool(f.metadata.get(OMIT_AT_DEFAULT)) and getattr(v, f.name) == f.default

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if not omitted(v, f)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(obj)


def canonical_json(obj) -> str:
    return json.dumps(to_dict(obj) if dataclasses.is_dataclass(obj) else obj, sort_keys=True, separators=(",", ":"))


def recipe_hash(obj) -> str:
    """sha256 of a recipe's canonical JSON: equal recipes, equal hashes."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (["a", "b", "c"], value); the value is read as TOML, else a string."""
    if "=" not in text:
        raise UserError(f"override {text!r} is not of the form key.path=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def apply_override(data: dict, path: list[str], value: Any) -> None:
    """Set ``data[path[0]][path[1]]... = value`` in place, making missing tables."""
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise UserError(f"override {'.'.join(path)}: '{part}' is not a table")
    node[path[-1]] = value


SET_HELP = "override a recipe value: KEY.PATH=VALUE, the value read as TOML (a string if it is not); repeatable"


def add_set_argument(parser) -> None:
    """The override flag of every command that reads a recipe: ``--set KEY.PATH=VALUE``,
    repeatable, in ``args.set`` as the list of strings :func:`apply_overrides` takes."""
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)


def apply_overrides(data: dict, overrides: Iterable[str]) -> dict:
    """Apply ``key.path=value`` overrides (as ``--set`` gives them) to the recipe table
    ``data`` in order, in place; returns ``data``. A malformed one is a :class:`UserError`."""
    for text in overrides:
        apply_override(data, *parse_override(text))
    return data


def deep_merge(base: dict, top: dict) -> dict:
    """Tables merge key by key; any other value in ``top`` replaces the one in ``base``."""
    out = dict(base)
    for k, v in top.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
