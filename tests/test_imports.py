"""Imports point one way: kinematics <- estimation <- writing_rl <- calibration (DESIGN.md).

The command-line entry point (writing_rl/cli.py) is the one place that sees every package."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["kinematics", "estimation", "writing_rl", "calibration"]
EXEMPT = {ROOT / "writing_rl" / "cli.py"}


def _imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names & set(ORDER)


def test_imports_point_one_way():
    checked = 0
    for rank, package in enumerate(ORDER):
        allowed = set(ORDER[: rank + 1])
        for path in (ROOT / package).rglob("*.py"):
            checked += 1
            if path in EXEMPT:
                continue
            bad = _imported_packages(path) - allowed
            assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"
    assert checked >= 8  # the walk found the packages


def test_the_walk_catches_a_wrong_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("from calibration import fit\nimport writing_rl.sim\n")
    assert _imported_packages(module) == {"calibration", "writing_rl"}
