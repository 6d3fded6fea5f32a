"""Strict TOML/dict -> frozen dataclass parsing with errors that name the key, the file and the fix."""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from udon_mesh.errors import ConfigError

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
