"""The package's layers read top to bottom: an import graph of every ``import`` statement in
``clbench/`` (those inside functions too) has no cycle, ``clbench.control`` never imports
``clbench.methods``, and ``clbench.tasks`` never imports ``clbench.control``."""

from __future__ import annotations

import ast
from pathlib import Path

import clbench

ROOT = Path(clbench.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The clbench module a dotted name lives in (``clbench.a.b.Name`` -> ``clbench.a.b``)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _package(module: str) -> str:
    return module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]


def import_edges() -> dict[str, set[str]]:
    """module -> the clbench modules its import statements name."""
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = _package(module).split(".")
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                # ``from clbench import X``: an edge to clbench.X when X is a module
                targets = [f"{base}.{a.name}" for a in node.names]
            for target in targets:
                found = _resolve(target) if target.split(".")[0] == "clbench" else None
                if found is not None and found != module:
                    edges[module].add(found)
    return edges


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if colour.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in colour:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        colour[node] = 2
        return None

    for node in sorted(edges):
        if node not in colour:
            found = visit(node)
            if found:
                return found
    return None


def test_the_graph_sees_imports_inside_functions() -> None:
    edges = import_edges()
    assert "clbench.methods.base" in edges["clbench"]  # the package's lazy attributes import inside a function
    assert "clbench.config" in edges["clbench.teachers"]  # ``from clbench import config as cfg``


def test_no_import_cycle() -> None:
    cycle = _cycle(import_edges())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_a_planted_cycle_is_found() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def _crossing(lower: str, upper: str) -> list[str]:
    return sorted(f"{m} -> {t}" for m, ts in import_edges().items() if m.startswith(lower + ".")
                  for t in ts if t == upper or t.startswith(upper + "."))


def test_control_does_not_import_methods() -> None:
    assert _crossing("clbench.control", "clbench.methods") == []


def test_tasks_do_not_import_control() -> None:
    assert _crossing("clbench.tasks", "clbench.control") == []


def test_the_builtin_modules_are_derived_from_what_registers() -> None:
    from clbench import registry

    modules = registry.builtin_modules()
    assert "clbench.methods.mdgps" in modules and "clbench.tasks.peg" in modules
    assert "clbench.methods.base" not in modules and "clbench.tasks.mujoco_sim" not in modules
    registered = {type_.__module__ for reg in (registry.METHODS, registry.TASKS)
                  for type_ in (e.value for e in reg.entries() if e.source == "clbench")}
    assert registered <= set(modules)


def test_a_builtin_module_that_fails_to_import_is_an_error(monkeypatch) -> None:
    import pytest

    from clbench import registry

    monkeypatch.setattr(registry, "builtin_modules", lambda: ["clbench.tasks.no_such_module"])
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        registry.load_builtins()


def test_the_builtin_index_is_current() -> None:
    import json

    from clbench import registry

    assert json.loads(registry.INDEX.read_text()) == registry.build_index(), \
        "clbench/builtins.json is stale: run python scripts/registry_index.py"


def test_listing_and_name_errors_import_nothing_heavy() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from clbench.cli import main\n"
        "assert main(['list']) == 0\n"
        "assert main(['run', '--method', 'nosuch', '--seq', 'pendulum']) == 2\n"
        "assert main(['run', '--method', 'pgpl', '--seq', 'peg,nosuch']) == 2\n"
        "assert main(['run', '--method', 'pgpl', '--seq', 'peg', '--set', 'novalue']) == 2\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'pandas', 'rerun', 'gymnasium') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "unknown method 'nosuch'" in res.stderr and "unknown task or sequence 'nosuch'" in res.stderr
    assert "pgpl" in res.stdout and "peg4" in res.stdout and "door opening" in res.stdout
