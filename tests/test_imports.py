"""The import graph of memctrl, collectors and losses has no cycle, and the layers import one way only."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("memctrl", "collectors", "losses")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Every module's imports of our own modules, at module level and inside functions alike."""
    modules = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges = set()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + [base]).strip(".")
                # "from pkg import sub" imports the submodule; "from pkg import name" imports pkg itself
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:  # "pkg.mod.Class" -> "pkg.mod"
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycle_anywhere():
    graph = import_graph()
    assert "memctrl.train" in graph and "memctrl.stages" in graph["memctrl.train"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_layers_import_downwards_only():
    graph = import_graph()
    for module, edges in graph.items():
        if module.startswith("memctrl.backbones"):  # the agent protocol and hf never import an env
            assert not any(e.startswith("memctrl.envs") for e in edges), (module, edges)
        if module.startswith(("memctrl.backbones", "memctrl.envs", "memctrl.experts", "collectors", "losses")):
            assert not edges & {"memctrl.train", "memctrl.evaluate", "memctrl.config", "memctrl.stages"}, (module, edges)
    # The evaluation library sits under the stages that run it; only the command lines sit above the stage table.
    assert not graph["memctrl.evaluation"] & {"memctrl.train", "memctrl.evaluate", "memctrl.config", "memctrl.stages"}
    assert "memctrl.train" not in graph["memctrl.evaluate"]


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_training_draws_its_plots_without_a_command_line():
    graph = import_graph()
    assert "memctrl.plots" in graph["memctrl.policy_iteration"]
    importers = sorted(module for module, edges in graph.items() if "memctrl.visualize" in edges)
    assert importers == [], importers  # memctrl.visualize is a command line: nothing imports it
    assert not graph["memctrl.plots"] & {"memctrl.visualize", "memctrl.filmstrip", "memctrl.factories"}
