"""The suite is written from docs/protocol.md, the DBC and the profile TOML only: no module of
tests/conformance imports the project's packages (they are used as processes, and hil_local
only through python-can's interface registry)."""

import ast
from pathlib import Path

import pytest

FORBIDDEN = {"hil", "controller", "plant_emulator"}
HERE = Path(__file__).parent
MODULES = sorted(HERE.glob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=[p.name for p in MODULES])
def test_no_import_of_the_project(path: Path) -> None:
    tree = ast.parse(path.read_text(), str(path))
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names if a.name.split(".")[0] in FORBIDDEN]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] in FORBIDDEN:
                bad.append(node.module)
        elif isinstance(node, ast.Call) and getattr(node.func, "id", "") == "__import__":
            bad.append(ast.unparse(node))
    assert bad == []


def test_the_suite_is_all_here() -> None:
    assert len(MODULES) >= 10
