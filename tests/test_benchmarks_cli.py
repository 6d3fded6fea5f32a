"""Every script under benchmarks/ imports and parses its options: its ``--help`` is shown (in this process, with the
typer app the script's ``__main__`` builds), so a benchmark nothing has run for a while cannot rot silently."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from udon_mesh.cli.common import user_errors

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(p for p in BENCHMARKS.glob("*.py") if '__name__ == "__main__"' in p.read_text())


@pytest.fixture(scope="module", autouse=True)
def benchmarks_on_path():
    sys.path.insert(0, str(BENCHMARKS))  # the scripts import their siblings (live_team, netns) by name
    yield
    sys.path.remove(str(BENCHMARKS))


def test_the_benchmarks_are_found():
    assert len(SCRIPTS) >= 15, [p.name for p in SCRIPTS]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_a_benchmark_shows_its_help(script: Path):
    module = importlib.import_module(script.stem)
    wrapped = "user_errors(main)" in script.read_text()
    app = typer.Typer()
    app.command()(user_errors(module.main) if wrapped else module.main)
    res = CliRunner().invoke(app, ["--help"])
    assert res.exit_code == 0, res.output
    assert "Usage:" in res.output and "--help" in res.output
    assert not re.search(r"Traceback|Error", res.output), res.output
