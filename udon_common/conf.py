"""Strict TOML/dict -> frozen dataclass parsing with errors that name the key, the file and the fix; field docs."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from udon_common.errors import ConfigError

T = TypeVar("T")


def parse_dataclass(cls: type[T], data: dict[str, Any], *, where: str, file: str | Path | None = None) -> T:
    """Build ``cls`` from ``data``; reject unknown keys and wrong types.

    ``where`` is the dotted key path of ``data`` inside the file (e.g. ``"datasets.scene0000"``), used in errors.
    Nested dataclass fields are parsed recursively; tuples and lists are accepted for tuple fields.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{_loc(file)}'{where}' must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{_loc(file)}unknown key '{where}.{unknown[0]}'; known keys are: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, where=f"{where}.{name}", file=file)
    try:
        return cls(**kwargs)
    except TypeError as err:  # a required field is missing
        raise ConfigError(f"{_loc(file)}'{where}': {err}") from None
    except ValueError as err:  # __post_init__ validation
        raise ConfigError(f"{_loc(file)}'{where}': {err}") from None


def _loc(file: str | Path | None) -> str:
    return f"{file}: " if file else ""


def _coerce(hint: Any, value: Any, *, where: str, file: str | Path | None) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where=where, file=file)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{_loc(file)}'{where}' has the wrong type")
    if dataclasses.is_dataclass(hint):
        return parse_dataclass(hint, value, where=where, file=file)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_loc(file)}'{where}' must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where=where, file=file) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{_loc(file)}'{where}' must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, where=where, file=file) for a, v in zip(args, value))
    if origin in (list,):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_loc(file)}'{where}' must be an array, got {value!r}")
        return [_coerce(args[0], v, where=where, file=file) for v in value] if args else list(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{_loc(file)}'{where}' must be a table, got {value!r}")
        return {k: _coerce(args[1], v, where=f"{where}.{k}", file=file) for k, v in value.items()}
    if hint is typing.Any:
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_loc(file)}'{where}' must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_loc(file)}'{where}' must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_loc(file)}'{where}' must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_loc(file)}'{where}' must be a string, got {value!r}")
        return value
    return value


# -- field documentation: the comment on each field is its one-line doc (CLI help, docs/agents-toml.md) ----------
@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its doc: the ``# comment`` at the end of the field's line, after any full-line comments right
    above it (joined). Read from the class's source, so the dataclass is the only place a setting is described."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, tuple[str, bool]] = {}  # line -> (comment text, alone on its line)
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            alone = not tok.line[: tok.start[1]].strip()
            comments[tok.start[0]] = (tok.string.lstrip("#").strip(), alone)
    docs: dict[str, str] = {}
    cls_node = ast.parse(source).body[0]
    for node in getattr(cls_node, "body", []):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above, line = [], node.lineno - 1
        while line in comments and comments[line][1]:
            above.insert(0, comments[line][0])
            line -= 1
        trailing = comments.get(node.end_lineno or node.lineno)
        parts = above + ([trailing[0]] if trailing and not trailing[1] else [])
        docs[node.target.id] = " ".join(p for p in parts if p)
    return docs


def type_name(hint: Any) -> str:
    """A short readable name of a field's type: ``int``, ``float or none``, ``array of int``, ``table``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("none" if a is type(None) else type_name(a) for a in args)
    if origin in (tuple, list):
        return f"array of {type_name(args[0])}" if args else "array"
    if origin is dict or dataclasses.is_dataclass(hint):
        return "table"
    return {int: "int", float: "float", str: "string", bool: "bool"}.get(hint, getattr(hint, "__name__", str(hint)))
