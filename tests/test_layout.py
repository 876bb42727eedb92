"""DESIGN.md's import direction: safedrl (core) ← envs ← controllers ← studies; only
the CLI package safedrl/cli/, a leaf nothing imports, wires them together."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "safedrl" / "cli"
FORBIDDEN = {
    "safedrl": {"envs", "controllers", "studies"},
    "envs": {"controllers", "studies"},
    "controllers": {"studies"},
}


def _imported_top_levels(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_flow_one_way(package):
    for path in (ROOT / package).rglob("*.py"):
        if CLI in path.parents:
            continue
        bad = _imported_top_levels(path) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_nothing_imports_the_cli():
    for path in ROOT.glob("*/**/*.py"):
        if ".venv" in path.parts or CLI in path.parents or "tests" in path.parts:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("safedrl.cli"):
                pytest.fail(f"{path} imports safedrl.cli")
