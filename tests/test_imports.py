"""Imports point one way (DESIGN.md), between packages and between `writing_rl`'s rooms, and no
two modules import each other, however indirectly.

Packages: kinematics <- estimation <- writing_rl <- calibration; `writing_rl/apps/` (the command
line, benchmarks and demos) is the one place that sees every package. Rooms of `writing_rl`:
sim <- sense <- task <- learn <- deploy <- apps, with `writing_rl.errors` at the root for all;
the simulator imports neither `kinematics` nor `estimation`; evaluation and deployment never
import the trainer. Every `import` counts, also those inside functions: a lazy import hides a
cycle from Python, not from the reader."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["kinematics", "estimation", "writing_rl", "calibration"]
ROOMS = ["sim", "sense", "task", "learn", "deploy", "apps"]
APPS = ROOT / "writing_rl" / "apps"
NEVER = {
    "writing_rl.sim": {"kinematics", "estimation"},
    "writing_rl.learn.evaluate": {"writing_rl.learn.train"},
    "writing_rl.deploy": {"writing_rl.learn.train"},
}


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every absolute module name that `path` imports, anywhere in the file; `from a import b`
    also yields `a.b` (which counts only where it is a module)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _imported_packages(path: Path) -> set[str]:
    return {n.split(".")[0] for n in _imports(path)} & set(ORDER)


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "writing_rl" and len(parts) > 1 and parts[1] in ROOMS else None


def _project_modules(root: Path = ROOT, packages=ORDER) -> dict[str, Path]:
    return {_module_name(p, root): p for pkg in packages for p in (root / pkg).rglob("*.py")}


def _graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports (packages' `__init__` files only by name)."""
    return {m: {n for n in _imports(p) if n in modules and n != m} for m, p in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as the modules along it, or None (depth-first, colouring nodes)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n) :] + [n]
            if n not in state and (found := visit(n)):
                return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_imports_point_one_way_between_packages():
    checked = 0
    for rank, package in enumerate(ORDER):
        allowed = set(ORDER[: rank + 1])
        for path in (ROOT / package).rglob("*.py"):
            checked += 1
            if APPS in path.parents:
                continue
            bad = _imported_packages(path) - allowed
            assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"
    assert checked >= 8  # the walk found the packages


def test_rooms_import_one_way():
    modules = _project_modules()
    checked = 0
    for module, path in modules.items():
        room = _room(module)
        if room is None:
            continue
        checked += 1
        for name in _imports(path):
            other = _room(name)
            if other is not None:
                assert ROOMS.index(other) <= ROOMS.index(room), f"{module} imports {name}"
    assert checked >= 25  # every room's modules were walked


def test_forbidden_imports():
    for module, path in _project_modules().items():
        for prefix, banned in NEVER.items():
            if module == prefix or module.startswith(prefix + "."):
                hits = {
                    n for n in _imports(path) for b in banned if n == b or n.startswith(b + ".")
                }
                assert not hits, f"{module} imports {sorted(hits)}"


def test_no_import_cycles():
    graph = _graph(_project_modules())
    assert len(graph) >= 60
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


def test_the_walk_catches_a_wrong_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("from calibration import fit\nimport writing_rl.sim\n")
    assert _imported_packages(module) == {"calibration", "writing_rl"}
    assert _room("writing_rl.deploy.export") == "deploy" and _room("writing_rl.errors") is None


def test_the_walk_catches_a_cycle(tmp_path):
    # a -> b -> c -> a, through a lazy import in a function, beside an acyclic d -> a
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("from pkg.b import x\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import c\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    (pkg / "d.py").write_text("import pkg.a\n")
    modules = _project_modules(tmp_path, ["pkg"])
    assert _cycle(_graph(modules)) == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]
    (pkg / "c.py").write_text("x = 1\n")
    assert _cycle(_graph(_project_modules(tmp_path, ["pkg"]))) is None
