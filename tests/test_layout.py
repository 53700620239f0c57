"""The layout of the house (docs/development.md): the project's modules import one another without a cycle, and
each layer imports only the layers below it. Read from the source (every import, those inside functions too), so
nothing is imported here."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs_jax", "sims", "tart_jax", "experiments", "benchmarks")
# what each top-level package may import of the project: the envs and simulators know no learner, the learner
# knows no experiment, and the learner and the simulators see the envs only through their spec (envs_jax.spec)
ALLOWED = {
    "envs_jax": {"envs_jax"},
    "sims": {"sims", "envs_jax.spec"},
    "tart_jax": {"tart_jax", "envs_jax.spec"},
    "experiments": {"experiments", "tart_jax", "envs_jax", "sims"},
    "benchmarks": {"benchmarks", "experiments", "tart_jax", "envs_jax", "sims"},
}


def allowed(module: str, target: str) -> bool:
    """Whether `module` may import `target` (a package in ALLOWED names all its modules, a module only itself)."""
    return any(target == rule or target.startswith(rule + ".") for rule in ALLOWED[module.split(".")[0]])


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the project modules it imports}. `from package import module` is an edge to the module only (the
    package's __init__ runs first, as for every submodule, and is no edge of its own)."""
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                submodules = {f"{node.module}.{alias.name}" for alias in node.names}
                targets.update(submodules & modules.keys())
                if submodules - modules.keys():  # names defined in the module itself
                    targets.add(node.module)
        graph[name] = {target for target in targets if target in modules and target != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_cycles_finds_a_cycle_and_only_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.timeout(60)
def test_the_project_modules_import_one_another_without_a_cycle():
    modules = project_modules()
    assert len(modules) > 50 and "tart_jax.ppo" in modules and "sims.aircombat.pool" in modules
    assert cycles(import_graph(modules)) == []


@pytest.mark.timeout(60)
def test_each_layer_imports_only_the_layers_below_it():
    graph = import_graph(project_modules())
    wrong = sorted(
        f"{module} imports {target}"
        for module, targets in graph.items()
        for target in targets
        if not allowed(module, target)
    )
    assert wrong == []


def test_the_formatter_lays_out_every_line():
    """No formatter-off markers (docs/development.md): `ruff format` decides every line's layout."""
    markers = tuple("# fmt: " + word for word in ("skip", "off"))  # spelled apart, so this file holds neither
    marked = [
        f"{path.relative_to(ROOT)}:{number}"
        for package in (*PACKAGES, "tests")
        for path in sorted((ROOT / package).rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if any(marker in line for marker in markers)
    ]
    assert marked == []


def test_no_module_is_over_400_lines():
    """Small modules whose names say what they hold (docs/development.md): a module that grows past 400 lines is
    split by what it holds."""
    long = [
        f"{path.relative_to(ROOT)}: {count}"
        for package in (*PACKAGES, "tests")
        for path in sorted((ROOT / package).rglob("*.py"))
        if (count := len(path.read_text().splitlines())) > 400
    ]
    assert long == []
