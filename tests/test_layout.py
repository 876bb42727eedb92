"""The layers of docs/design.md, each importing only those below it:

core (``safedrl/`` but ``app/`` and ``cli/``) ← ``envs`` ← ``controllers`` ← ``safedrl/app/``
← ``studies`` ← ``safedrl/cli/``, the leaf nothing imports."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
APP = ROOT / "safedrl" / "app"
CLI = ROOT / "safedrl" / "cli"

# layer → its folder(s) and the modules it must not import (a prefix matches its submodules)
LAYERS = {
    "core": ([ROOT / "safedrl"], ("envs", "controllers", "studies", "safedrl.app",
                                  "safedrl.cli")),
    "envs": ([ROOT / "envs"], ("controllers", "studies", "safedrl.app", "safedrl.cli")),
    "controllers": ([ROOT / "controllers"], ("studies", "safedrl.app", "safedrl.cli")),
    "app": ([APP], ("studies", "safedrl.cli")),
    "studies": ([ROOT / "studies"], ("safedrl.cli",)),
}


def _layer_files(layer: str) -> list[Path]:
    folders, _ = LAYERS[layer]
    files = [p for f in folders for p in f.rglob("*.py")]
    if layer == "core":  # the two packages inside safedrl/ that sit above the core
        files = [p for p in files if APP not in p.parents and CLI not in p.parents]
    return files


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}  # from safedrl import app
    return names


def _matches(module: str, banned: str) -> bool:
    return module == banned or module.startswith(banned + ".")


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_imports_flow_one_way(layer):
    _, banned = LAYERS[layer]
    files = _layer_files(layer)
    assert files, f"no files in layer {layer}"
    for path in files:
        bad = sorted({b for m in _imported_modules(path) for b in banned if _matches(m, b)})
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_check_sees_a_forbidden_import(tmp_path):
    # The test above must be able to fail: a core module importing the app layer is caught.
    bad = tmp_path / "bad.py"
    bad.write_text("from safedrl.app.bind import prepare_run\nimport envs.highway\n")
    found = _imported_modules(bad)
    assert any(_matches(m, "safedrl.app") for m in found)
    assert any(_matches(m, "envs") for m in found)


def test_nothing_imports_the_cli():
    for path in ROOT.glob("*/**/*.py"):
        if ".venv" in path.parts or CLI in path.parents or "tests" in path.parts:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("safedrl.cli"):
                pytest.fail(f"{path} imports safedrl.cli")
