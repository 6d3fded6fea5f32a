"""The shape of the house (STYLE.md): package layering, file and function sizes, one CLI package."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("udon_common", "transport", "udon_mesh")
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def sources(*roots: str, suffixes=(".py",)) -> list[Path]:
    return sorted(p for root in roots for p in (REPO / root).rglob("*") if p.suffix in suffixes and p.is_file())


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_lower_layers_import_nothing_from_the_layers_above():
    """udon_common imports neither transport nor udon_mesh; transport never imports udon_mesh."""
    above = {"udon_common": ("transport", "udon_mesh"), "transport": ("udon_mesh",)}
    wrong = [
        f"{path.relative_to(REPO)} imports {name}"
        for layer, forbidden in above.items()
        for path in sources(layer)
        for name in imported_modules(path)
        if name.split(".")[0] in forbidden
    ]
    assert not wrong, wrong


def test_no_file_over_500_lines():
    long = [
        f"{p.relative_to(REPO)}: {n}"
        for p in sources(*PACKAGES, "tests", "benchmarks", "tools", suffixes=(".py", ".cpp"))
        if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES
    ]
    assert not long, long


def test_no_function_over_80_lines_outside_tests():
    long = []
    for path in sources(*PACKAGES, "benchmarks", "tools"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name}: {n} lines")
    assert not long, long


def test_typer_apps_live_in_the_cli_package():
    """Every typer app and command is defined under udon_mesh/cli/ (the CLI lives in one place)."""
    outside = [
        str(p.relative_to(REPO))
        for p in sources(*PACKAGES)
        if "typer" in {n.split(".")[0] for n in imported_modules(p)} and "udon_mesh/cli" not in str(p)
    ]
    assert not outside, outside


def _is_main_guard(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Compare)
        and isinstance(node.test.left, ast.Name)
        and node.test.left.id == "__name__"
    )


def test_a_main_guard_is_the_last_statement_of_its_module():
    """``python -m module`` runs the guard as it reaches it: whatever the module defines below it does not exist
    yet (udon_mesh.cli.collect's ``show`` did not, and ``python -m udon_mesh.cli.collect`` failed)."""
    early = []
    for path in sources(*PACKAGES, "benchmarks", "tools"):
        body = ast.parse(path.read_text()).body
        early += [f"{path.relative_to(REPO)}:{n.lineno}" for n in body[:-1] if _is_main_guard(n)]
    assert not early, early
