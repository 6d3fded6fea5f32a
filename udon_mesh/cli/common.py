"""Helpers shared by every CLI: user errors without tracebacks, shared options, device choice."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Callable, TypeVar

import typer

from udon_mesh.errors import UdonError

F = TypeVar("F", bound=Callable)

CONFIG_OPTION = typer.Option(
    None, "--config", "-c", help="Team config (agents.toml). Default: ./agents.toml if present, else built-in defaults."
)


def user_errors(fn: F) -> F:
    """Turn a :class:`UdonError` raised by ``fn`` into a one-line message on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except UdonError as err:
            typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            typer.secho("interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def default_config_path(path: Path | None) -> Path | None:
    """The agents.toml to read: the given one, else ./agents.toml when it exists, else None (built-ins)."""
    if path is not None:
        if not path.is_file():
            raise UdonError(f"config file {path} does not exist; pass --config PATH to an agents.toml")
        return path
    here = Path("agents.toml")
    return here if here.is_file() else None


def eprint(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
