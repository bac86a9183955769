"""The layout's rules, checked on the source: no import cycle in sweep/ or model/ (imports
inside functions count: a cycle kept alive by a late import is still a cycle), model/ never
imports sweep/, and the worker side never imports the scheduler."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

from sweep.states import CLAIMABLE, DISPLAY_ORDER, FINISH_STATUSES, FINISHED, RUN_STATUSES, SETTLED

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "sweep")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _is_main_guard(node: ast.If) -> bool:
    # `if __name__ == "__main__":` runs only when the file is the script, a module of its own
    # (`__main__`): what it imports cannot close a cycle through this module.
    t = node.test
    return (isinstance(t, ast.Compare) and isinstance(t.left, ast.Name) and t.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in t.comparators))


def imported_names(path: Path, name: str) -> set[str]:
    """Every module `path` imports when imported, at any depth (not under `if TYPE_CHECKING:`
    or `if __name__ == "__main__":`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and (_is_type_checking(node) or _is_main_guard(node)):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules importing it runs (each imported module and its parent
    packages, whose __init__ runs first)."""
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for target in imported_names(path, name):
            parts = target.split(".")
            for i in range(1, len(parts) + 1):
                prefix = ".".join(parts[:i])
                if prefix in modules and prefix != name and not name.startswith(prefix + "."):
                    deps.add(prefix)
        graph[name] = deps
    return graph


def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    # The worker imports the trainer only once its run is claimed, inside a function.
    assert "model.train" in graph["sweep.execution.worker"]
    assert "sweep.search.pruning" in graph["sweep.execution.worker"]


def test_no_import_cycle_in_sweep_or_model():
    graph = import_graph()
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle: {' -> '.join(exc.args[1])}")


def test_a_cycle_is_detected(tmp_path):
    # The check itself: a two-module cycle through a function-level import is reported.
    graph = {"a": {"b"}, "b": {"a"}}
    with pytest.raises(graphlib.CycleError):
        tuple(graphlib.TopologicalSorter(graph).static_order())
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from sweep.execution import scheduler\n"
                   "if __name__ == '__main__':\n    import sweep.cli\n")
    names = imported_names(src, "sweep.m")
    assert "sweep.execution.scheduler" in names and "sweep.cli" not in names


def test_model_never_imports_sweep():
    graph = import_graph()
    offenders = {m: sorted(d for d in deps if d.startswith("sweep")) for m, deps in graph.items()
                 if m.startswith("model") and any(d.startswith("sweep") for d in deps)}
    assert offenders == {}


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for d in graph.get(m, ()):
            if d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


def test_the_worker_side_never_imports_the_scheduler_or_the_views():
    graph = import_graph()
    for side in ("sweep.execution.worker", "sweep.search.pruning"):
        reach = reachable(graph, side)
        assert not reach & {"sweep.execution.scheduler", "sweep.execution.launchers", "sweep.status",
                            "sweep.live", "sweep.cli", "sweep.search.runner"}, side


def test_views_read_runs_without_the_scheduler():
    graph = import_graph()
    assert "sweep.execution.scheduler" not in reachable(graph, "sweep.status")


def test_status_sets_partition_the_states():
    assert set(FINISH_STATUSES) | {"pending", "running"} == set(RUN_STATUSES) == set(DISPLAY_ORDER)
    assert set(SETTLED) < set(FINISHED) and "failed" in set(FINISHED) - set(SETTLED)
    assert not set(CLAIMABLE) & set(FINISHED)
