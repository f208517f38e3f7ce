"""The structure a newcomer can read, kept: no import cycle between the project's modules, the
packages import only downward (docs/architecture.md), no function over 80 lines, no class over 300,
the twin's process is wiring (under 300 lines) and imports nothing from the physical process."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ORDER = ("bridge", "physical", "learning", "twin", "experiments")  # each imports only those before it


def _modules() -> dict[str, ast.Module]:
    out = {}
    for pkg in ORDER:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = ast.parse(f.read_text(), str(f))
    return out


def _imports(name: str, tree: ast.Module, known: set) -> set:
    """The project modules ``name`` imports, anywhere in it (a function-level import counts)."""
    pkg = name if (ROOT / name.replace(".", "/")).is_dir() else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}  # `from pkg import module`
    return {m for m in out if m in known and m != name}


def _cycle(graph: dict[str, set]) -> list | None:
    """One import cycle of ``graph`` (a list of modules), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str):
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        stack.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_no_import_cycle_and_packages_import_only_downward():
    mods = _modules()
    graph = {m: _imports(m, t, set(mods)) for m, t in mods.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    upward = [(m, i) for m, deps in graph.items() for i in deps
              if ORDER.index(i.split(".")[0]) > ORDER.index(m.split(".")[0])]
    assert not upward, upward


def test_no_long_function_or_class():
    long = []
    for name, tree in _modules().items():
        for node in ast.walk(tree):
            n = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and n > 80:
                long.append(f"{name}:{node.name} ({n} lines, over 80)")
            elif isinstance(node, ast.ClassDef) and n > 300:
                long.append(f"{name}:{node.name} ({n} lines, over 300)")
    assert not long, long


def test_the_twin_s_process_is_wiring_and_needs_nothing_of_the_physical_process():
    assert len((ROOT / "twin" / "process.py").read_text().splitlines()) < 300
    mods = _modules()
    users = [m for m, t in mods.items() if m.startswith("twin") and "physical.process" in _imports(m, t, set(mods))]
    assert not users, users


def test_the_checks_find_what_they_look_for():
    """A cycle, an upward import and a long function are found (the checks above can fail)."""
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    tree = ast.parse("from .harness import run_live\nfrom experiments import common\n")
    assert _imports("experiments.common", tree, {"experiments.harness", "experiments", "experiments.common"}) == \
        {"experiments.harness", "experiments"}
    long = ast.parse("def f():\n" + "    x = 1\n" * 90)
    assert long.body[0].end_lineno - long.body[0].lineno + 1 > 80
