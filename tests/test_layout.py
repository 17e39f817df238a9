"""The package's layout: imports point down (no cycle, lazy imports included), and no suite or
backend name is compared as a string outside its registry."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import delock

PACKAGE = Path(delock.__file__).parent
REGISTRIES = {"suites/registry.py", "backends/registry.py"}


def _modules(package: Path) -> dict[str, Path]:
    out = {}
    for path in package.rglob("*.py"):
        parts = [package.name, *path.relative_to(package).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _target(name: str, modules: dict[str, Path]) -> str | None:
    """The package module an imported name lives in (a submodule, else its closest package)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """module -> the package's modules it imports anywhere in its body (function-level imports too:
    a lazy import that climbs back up is a cycle all the same)."""
    modules = _modules(package)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        parent = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = parent.split(".")[: len(parent.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                names = [f"{base}.{a.name}" for a in node.names] or [base]
            for name in names:
                if name.split(".")[0] == package.name:
                    target = _target(name, modules)
                    if target and target != mod:
                        graph[mod].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as err:
        return list(err.args[1])
    return None


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    assert "delock.suites.registry" in graph and graph["delock.cli"]  # the walk found the package
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle: {' -> '.join(cycle or [])}"


def test_the_walk_finds_a_cycle_through_a_lazy_relative_import(tmp_path):
    """The check can fail: a package whose module imports another inside a function, relatively,
    while that one imports it back at the top, has a cycle."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "data.py").write_text("def f():\n    from .sub import registry\n    return registry\n")
    (pkg / "sub" / "registry.py").write_text("from pkg.data import f\n")
    graph = import_graph(pkg)
    assert graph["pkg.data"] == {"pkg.sub.registry"} and graph["pkg.sub.registry"] == {"pkg.data"}
    assert set(find_cycle(graph)) == {"pkg.data", "pkg.sub.registry"}


def _name_comparisons(tree: ast.AST, names: set[str]) -> list[int]:
    """Lines where a string in `names` is an operand of ==, !=, in or not in."""
    lines = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Compare):
            continue
        operands = [node.left, *node.comparators]
        for op in operands:
            values = op.elts if isinstance(op, (ast.Tuple, ast.List, ast.Set)) else [op]
            if any(isinstance(v, ast.Constant) and v.value in names for v in values):
                lines.append(node.lineno)
    return lines


def test_no_suite_or_backend_name_is_compared_outside_its_registry():
    from delock.backends.registry import BACKENDS
    from delock.suites.registry import SUITES

    names = set(SUITES) | set(BACKENDS)
    found = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel in REGISTRIES:
            continue
        lines = _name_comparisons(ast.parse(path.read_text()), names)
        if lines:
            found[rel] = lines
    assert not found, f"suite / backend names compared as strings (use the registry): {found}"
    assert _name_comparisons(ast.parse('x = a == "tabletop" or b in ("libero", "z")'), names) == [1, 1]


def test_every_experiment_is_listed_with_what_it_backs():
    """experiments/ holds the studies; its README names, for each, the default or doc section it backs."""
    root = PACKAGE.parents[1]
    readme = (root / "experiments" / "README.md").read_text()
    for script in sorted((root / "experiments").glob("*.py")):
        assert f"| `{script.name}` |" in readme, f"experiments/README.md does not list {script.name}"
        compile(script.read_text(), str(script), "exec")
    for script in sorted((root / "bench").glob("*.py")):  # timings only: each prints what it measured
        compile(script.read_text(), str(script), "exec")
