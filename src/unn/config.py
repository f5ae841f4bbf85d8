"""Typed configuration dataclasses as TOML files and as command-line options.

One schema, three faces: a config dataclass (fields with docstrings, nested dataclasses as
sections), its TOML file (one table per section, the docstrings as comments) and its
command-line options (``--ppo.learning-rate``), whose ``--help`` text is the field's docstring,
as CleanRL does with tyro. Values read from a file or the command line are checked against the
fields' types here (an unknown key, a wrong type or a non-finite number is a ValueError naming
the file and the field); ranges and cross-field rules are each dataclass's own
``__post_init__`` checks.

Supported field types: ``bool``, ``int`` (an integral float such as ``3e6`` is accepted),
``float`` (finite), ``str``, ``Literal[...]`` of strings, ``X | None`` (None is "absent": TOML
has no null), ``X | Y`` (the first that fits), ``tuple[X, ...]``, ``Any`` (kept as read) and nested
config dataclasses: as a section, as an array of tables (``tuple[Config, ...]``) or as a table of
named sections (``dict[str, Config]``). A field without a default must be given.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import json
import math
import textwrap
import types
import typing
from collections.abc import Callable
from functools import cache
from typing import Any, Literal, TypeVar

T = TypeVar("T")


# ---------------------------------------------------------------------- schema
@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstrings written under a dataclass's fields (the string right after ``name: type = ...``)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source available (a frozen application): no help text
        return {}
    node = ast.parse(source).body[0]
    if not isinstance(node, ast.ClassDef):  # the source of a class is its class statement
        return {}
    body = node.body
    docs = {}
    for node, after in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def is_config(tp: Any) -> bool:
    """Whether a field type is a nested config dataclass (a section)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _union_members(tp: Any) -> tuple[Any, ...] | None:
    """The members of a union type other than None (None when ``tp`` is not a union)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return tuple(a for a in typing.get_args(tp) if a is not type(None))
    return None


def _optional_inner(tp: Any) -> Any:
    """``X`` for ``X | None``, else ``tp``."""
    members = _union_members(tp)
    return members[0] if members is not None and len(members) == 1 else tp


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


# ---------------------------------------------------------------------- values from files and options
def convert(value: Any, tp: Any, where: str) -> Any:
    """``value`` (as TOML or argparse gives it) as a value of field type ``tp``; ValueError naming ``where``."""
    members = _union_members(tp)
    if value is None and members is not None and len(members) < len(typing.get_args(tp)):
        return None  # from a JSON table (job specs): TOML itself has no null
    if members is not None and len(members) > 1:
        for member in members:
            with contextlib.suppress(ValueError):
                return convert(value, member, where)
        raise ValueError(f"{where}: expected {' or '.join(map(_describe, members))}, got {value!r}")
    tp = _optional_inner(tp)
    if tp is Any:
        return value
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected an array, got {value!r}")
        return tuple(convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where}: must be one of {list(args)}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)  # 3e6 is how budgets are usually written
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config field type {tp!r} at {where}")


def _describe(tp: Any) -> str:
    """What a value of field type ``tp`` is, for an error message."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        return "an array"
    if origin is Literal:
        return f"one of {list(typing.get_args(tp))}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def from_table(cls: type[T], data: Any, where: str, section: str = "") -> T:
    """Build config ``cls`` from a (TOML) table, nested tables for its sections.

    Missing fields take their defaults (a field without one is an error). ``where`` (a file name,
    or "command line") and the dotted field name start every error message.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: {section or 'config'}: expected a table, got {data!r}")
    names = [f.name for f in _fields(cls)]
    place = _place(section) if section else "the top level"
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown} in {place}; known fields are {names}")
    missing = [f.name for f in _fields(cls) if _required(f) and f.name not in data]
    if missing:
        raise ValueError(f"{where}: missing field {missing[0]!r} in {place}")
    values = {}
    for name, value in data.items():
        hint = _hints(cls)[name]  # type: ignore[arg-type]  # mypy#11470: mypy finds no class Hashable
        values[name] = _field_value(value, hint, where, f"{section}.{name}" if section else name)
    try:
        return cls(**values)
    except ValueError as e:  # the dataclass's own range and consistency checks
        raise ValueError(f"{where}: {_place(section)}: {e}" if section else f"{where}: {e}") from None


def _place(section: str) -> str:
    """A section as TOML writes it: ``[ppo]``, ``[presets.full]``, or ``rows[2]`` for an array's table."""
    return section if section.endswith("]") else f"[{section}]"


def _field_value(value: Any, tp: Any, where: str, path: str) -> Any:
    """A field's value read from a table: a section, an array of tables, a table of sections, or a value."""
    inner = _optional_inner(tp)
    if value is None and inner is not tp:
        return None
    if is_config(inner):
        return from_table(inner, value, where, path)
    origin, args = typing.get_origin(inner), typing.get_args(inner)
    if origin is tuple and is_config(args[0]):
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: {path}: expected an array of tables, got {value!r}")
        return tuple(from_table(args[0], v, where, f"{path}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where}: {path}: expected a table, got {value!r}")
        return {key: _field_value(v, args[1], where, f"{path}.{key}") for key, v in value.items()}
    return convert(value, tp, f"{where}: {path}")


def merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` on top, section by section."""
    out = dict(base)
    for key, value in overrides.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def set_path(table: dict[str, Any], path: str, value: Any) -> None:
    """Set dotted ``path`` (``ppo.gamma``) in a nested table."""
    *sections, name = path.split(".")
    for section in sections:
        table = table.setdefault(section, {})
    table[name] = value


def leaf_paths(table: dict[str, Any], prefix: str = "") -> set[str]:
    """The dotted paths (``ppo.gamma``) of a nested table's values, as `set_path` takes them."""
    paths = set()
    for key, value in table.items():
        paths |= leaf_paths(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key}
    return paths


# ---------------------------------------------------------------------- TOML out
def to_toml(config: Any, header: str = "") -> str:
    """``config`` as a TOML file: top-level fields, then one table per section; docstrings as comments.

    Fields that are None are left out (absent means None when read back).
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()] + [""] * bool(header)
    _table_lines(config, "", lines)
    return "\n".join(lines).strip("\n") + "\n"


def _table_lines(config: Any, section: str, lines: list[str]) -> None:
    docs, sections = field_docs(type(config)), []  # type: ignore[arg-type]  # mypy#11470: mypy finds no class Hashable
    if section:
        lines += ["", f"[{section}]"]
    for f in _fields(type(config)):
        value = getattr(config, f.name)
        if is_config(type(value)):
            sections.append((f.name, value))
            continue
        if value is None:
            continue
        if f.name in docs:
            lines += [f"# {line}" for line in textwrap.wrap(docs[f.name], 100)]
        lines.append(f"{f.name} = {toml_value(value)}")
    for name, value in sections:
        _table_lines(value, f"{section}.{name}" if section else name, lines)


def toml_value(value: Any) -> str:
    """One TOML value: a boolean, number, string or array of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)  # JSON's string escapes are valid in TOML basic strings
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as a TOML value")


# ---------------------------------------------------------------------- command-line options
def add_options(
    parser: argparse.ArgumentParser,
    cls: type,
    namespace: str,
    aliases: dict[str, tuple[str, ...]] | None = None,
    exclude: frozenset[str] = frozenset(),
    section: str = "",
    parsers: dict[str, Callable[[str], Any]] | None = None,
) -> None:
    """One option per field of ``cls`` (``--ppo.learning-rate`` for a section's field), help from its docstring.

    Options that are not given stay out of the parsed namespace, so only what the user typed
    overrides a config file. ``aliases`` gives extra spellings (``{"env.task": ("--task",)}``);
    ``exclude`` leaves dotted fields out; ``parsers`` gives dotted fields an argparse type of their
    own (a range checked as the option is read). `option_values` reads them back under ``namespace``.
    """
    aliases, parsers = aliases or {}, parsers or {}
    docs = field_docs(cls)
    for f in _fields(cls):
        path = f"{section}.{f.name}" if section else f.name
        tp = _optional_inner(_hints(cls)[f.name])
        if path in exclude:
            continue
        if is_config(tp):
            add_options(parser, tp, namespace, aliases, exclude, path, parsers)
            continue
        default = _default(f)
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        text = docs.get(f.name, "") + ("" if default in (None, ()) else f" (default: {shown})")
        kwargs: dict[str, Any] = {"dest": f"{namespace}:{path}", "default": argparse.SUPPRESS, "help": _escape(text)}
        origin = typing.get_origin(tp)
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            inner = typing.get_args(tp)[0]
            kwargs |= {"nargs": "+", "type": _parse(inner), "metavar": _metavar(inner)}
        else:
            kwargs |= {"type": parsers.get(path, _parse(tp)), "metavar": _metavar(tp)}
            if origin is Literal:
                kwargs |= {"choices": typing.get_args(tp), "metavar": None}
        parser.add_argument("--" + path.replace("_", "-"), *aliases.get(path, ()), **kwargs)


def option_values(args: argparse.Namespace, namespace: str) -> dict[str, Any]:
    """The options `add_options` made under ``namespace`` that were given, as a nested table."""
    table: dict[str, Any] = {}
    for dest, value in vars(args).items():
        if dest.startswith(f"{namespace}:"):
            set_path(table, dest.split(":", 1)[1], list(value) if isinstance(value, list) else value)
    return table


def _escape(text: str) -> str:
    return text.replace("%", "%%")  # argparse %-formats help strings


def _metavar(tp: Any) -> str:
    return {int: "INT", float: "FLOAT", str: "TEXT"}.get(tp, "VALUE")


def _parse(tp: Any) -> Any:
    if tp is int:
        return parse_int
    if tp is float:
        return float
    return str


def parse_int(text: str) -> int:
    """An integer option: ``3000000`` or ``3e6``."""
    try:
        value = float(text)
        if not (math.isfinite(value) and value.is_integer()):
            raise ValueError
        return int(value) if "e" in text.lower() or "." in text else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
