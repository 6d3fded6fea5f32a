"""Helpers shared by every CLI: user errors without tracebacks, shared options, device choice."""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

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


class ProgressLog:
    """Progress for long jobs: a rich bar on a terminal, otherwise one plain line per ``every`` fraction."""

    def __init__(self, label: str, every: float = 0.05) -> None:
        self.label, self.every, self._next = label, every, 0.0
        self.tty = sys.stderr.isatty()
        self._bar = None
        if self.tty:
            self._bar = Progress(
                TextColumn(f"[bold]{label}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                transient=False,
            )
            self._task = self._bar.add_task(label, total=None, info="")
        self._start = None

    def __enter__(self) -> ProgressLog:
        self._start = time.time()
        if self._bar is not None:
            self._bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)

    def update(self, done: int, total: int, info: str = "") -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total, info=info)
            return
        frac = done / max(1, total)
        if frac >= self._next or done == total:
            elapsed = time.time() - (self._start or time.time())
            eprint(f"{self.label}: {done}/{total} ({100 * frac:.0f}%) {info} [{elapsed:.0f} s]")
            self._next = frac + self.every
