"""README.md is a user's guide that stays true to the code: at most 250 lines, every command in it parses (its
subcommand and options exist: each is run with --help appended), every file it links to exists."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from udon_mesh.cli import agent, collect, feed, link, main

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
APPS = {
    "udon": main.app,
    "udon-agent": agent.app,
    "udon-link": link.app,
    "udon-collect": collect.app,
    "udon-feed": feed.app,
}
RUN_BY_CI = ("pip", "python", "python3", "ruff")  # .ci/run runs the install, the tests and the linter itself


def readme_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", README, re.S)
    lines = [line.split("#")[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line]


def test_readme_is_a_short_guide():
    assert len(README.splitlines()) <= 250


@pytest.mark.parametrize("line", readme_commands())
def test_every_readme_command_parses(line):
    prog, *args = shlex.split(line)
    if prog in RUN_BY_CI:
        return
    assert prog in APPS, f"README runs {prog!r}, which is not a command of this package"
    res = CliRunner().invoke(APPS[prog], [*args, "--help"], prog_name=prog)
    assert res.exit_code == 0, f"{line}: {res.output}"


def test_every_linked_file_exists():
    links = re.findall(r"\]\(((?:docs|udon_mesh|tools|benchmarks)/[^)#]+)", README)
    missing = [p for p in links if not (REPO / p).exists()]
    assert links and not missing, missing
