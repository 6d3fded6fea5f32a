"""Typer options: those built from the typed config dataclasses, and the network options of the team CLIs.

A command lists the config fields it exposes (:class:`Opt`); each option's type, default and help come from the
dataclass field (its comment, ``udon_common.conf.field_docs``), so a setting is declared once::

    SIM = ConfigOptions(SimConfig, {"n_agents": Opt("--agents", "-n"), "consensus.rho": Opt("--rho"), ...})

    @SIM.command
    def sim_command(cfg: SimConfig, out: Path = typer.Option(...)) -> None: ...

The decorated function gets one option per entry in its signature and is called with ``cfg``: the default config
with the options given on the command line applied (its ``__post_init__`` checks them; a ConfigError is a
one-line error).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import typer

from udon_common.conf import field_docs
from udon_common.errors import ConfigError

LISTEN_OPTION = typer.Option(
    None,
    "--listen",
    "-l",
    help="Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable). Default: \\[\\[agents]].listen, else "
    "transport.listen, else tcp/127.0.0.1:0.",
)
CONNECT_OPTION = typer.Option(
    None,
    "--connect",
    "-e",
    help="Endpoint of another agent or router, e.g. tcp/192.168.1.12:7447 (repeatable). Default: "
    "\\[\\[agents]].connect, else transport.connect.",
)


@dataclass(frozen=True)
class Opt:
    """How one config field appears on a command line."""

    name: str  # the long option, e.g. "--agents"
    short: str | None = None  # e.g. "-n"
    parse: Callable[[str], Any] | None = None  # text -> value, for fields typer cannot read (tuples, rates)
    help: str | None = None  # replaces the field's doc where the command needs other words


class ConfigOptions:
    """The options of ``cls``'s fields named in ``fields`` (dotted paths into nested dataclasses)."""

    def __init__(self, cls: type, fields: dict[str, Opt], *, base: Callable[[], Any] | None = None) -> None:
        self.cls, self.fields = cls, fields
        self.base = base or cls  # the config the options are applied to
        self._params = {path: self._parameter(path, opt) for path, opt in fields.items()}

    def _parameter(self, path: str, opt: Opt) -> inspect.Parameter:
        owner, name = resolve(self.cls, path)
        hint = typing.get_type_hints(owner)[name]
        default = getattr(self.base(), path.split(".")[0])
        for part in path.split(".")[1:]:
            default = getattr(default, part)
        doc = opt.help or field_docs(owner).get(name, "")
        long = opt.name if hint is not bool or "/" in opt.name else f"{opt.name}/--no-{opt.name[2:]}"  # on and off
        names = [long] + ([opt.short] if opt.short else [])
        if opt.parse is not None:  # given as text; None keeps the default
            return inspect.Parameter(
                _param_name(path),
                inspect.Parameter.KEYWORD_ONLY,
                annotation=str | None,
                default=typer.Option(None, *names, help=_help(doc, default)),
            )
        return inspect.Parameter(
            _param_name(path),
            inspect.Parameter.KEYWORD_ONLY,
            annotation=_cli_type(hint),
            default=typer.Option(default, *names, help=_help(doc)),
        )

    def build(self, values: dict[str, Any]) -> Any:
        """The base config with the given option values (by parameter name) applied."""
        changes = {}
        for path, opt in self.fields.items():
            value = values.get(_param_name(path))
            if opt.parse is not None:
                if value is None:
                    continue
                value = opt.parse(value)
            changes[path] = value
        try:
            return apply(self.base(), changes)
        except ValueError as err:  # a field's own check (__post_init__); ConfigErrors pass through as they are
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"{err} (check the options {', '.join(o.name for o in self.fields.values())})") from None

    def command(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn(cfg, **rest)`` as a typer command taking ``rest`` and one option per config field."""
        sig = inspect.signature(fn)
        hints = typing.get_type_hints(fn)  # fn's annotations may be strings (postponed evaluation)
        rest = [
            p.replace(annotation=hints.get(name, p.annotation)) for name, p in sig.parameters.items() if name != "cfg"
        ]
        generated = set(map(_param_name, self.fields))

        @functools.wraps(fn)
        def wrapper(**kwargs: Any) -> Any:
            cfg = self.build({k: kwargs.pop(k) for k in list(kwargs) if k in generated})
            return fn(cfg, **kwargs)

        params = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in rest] + list(self._params.values())
        wrapper.__signature__ = sig.replace(parameters=params, return_annotation=None)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        del wrapper.__wrapped__  # typer must read the new signature, not fn's
        return wrapper


def resolve(cls: type, path: str) -> tuple[type, str]:
    """(the dataclass that holds the field, its name) for a dotted ``path`` such as "map.mapper.rays_per_step"."""
    *parents, name = path.split(".")
    for part in parents:
        cls = typing.get_type_hints(cls)[part]
    if name not in {f.name for f in dataclasses.fields(cls)}:
        raise KeyError(f"{cls.__name__} has no field {name!r}")
    return cls, name


def apply(cfg: Any, changes: dict[str, Any]) -> Any:
    """``cfg`` with ``{dotted path: value}`` replaced, nested dataclasses rebuilt (so their checks run again)."""
    here = {k: v for k, v in changes.items() if "." not in k}
    nested: dict[str, dict[str, Any]] = {}
    for path, value in changes.items():
        if "." in path:
            head, tail = path.split(".", 1)
            nested.setdefault(head, {})[tail] = value
    here.update({head: apply(getattr(cfg, head), sub) for head, sub in nested.items()})
    return dataclasses.replace(cfg, **here)


def _param_name(path: str) -> str:
    return path.replace(".", "__")


def _cli_type(hint: Any) -> Any:
    """The annotation typer reads: ``float | None`` stays optional; others as they are."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0] | None if len(args) == 1 else str | None
    return hint


def _help(doc: str, default: Any = inspect.Parameter.empty) -> str:
    text = doc[:1].upper() + doc[1:] if doc else ""
    text = text.replace("[", "\\[")  # rich markup
    if default is not inspect.Parameter.empty and default not in (None, ()):
        text += f" [default: {default}]"
    return text
