"""The package's import graph: no cycles, and no module importing one above its layer.

The layers, lowest first; a module belongs to the layer of the longest prefix that names it,
and may import its own layer and those below. Imports inside functions count (they are how a
module reaches upward without a cycle); those under ``if TYPE_CHECKING:`` do not (they never
run).
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import ikml

LAYERS = [
    # foundations: no solver concepts
    ("ikml.options", "ikml.cache", "ikml.files", "ikml.extras", "ikml.registry", "ikml.method",
     "ikml.rows",
     "ikml.kernels", "ikml.lsq", "ikml.result", "ikml.robot", "ikml.tables.paper",
     "ikml.tables.table5", "ikml.solvers.timing"),
    ("ikml.inputs", "ikml.config", "ikml.cli", "ikml.targets", "ikml.figures", "ikml.objectives",
     "ikml.collision"),
    ("ikml.scoring",),  # the one error function
    ("ikml.problem", "ikml.frames", "ikml.tables.table4"),
    ("ikml.models", "ikml.data"),  # learned predictors and their datasets
    ("ikml.solvers",),
    ("ikml.api",),
    ("ikml.ik", "ikml.trajectory"),
    # the stages: what the command line runs
    ("ikml.generate", "ikml.train", "ikml.eval", "ikml.report", "ikml.view", "ikml.batch",
     "ikml.warmup"),
    ("ikml",),  # the package root re-exports the public API
]  # fmt: skip


def _modules() -> dict[str, Path]:
    root = Path(ikml.__file__).parent
    out = {}
    for path in root.rglob("*.py"):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        elif parts[-1] == "__main__":
            continue  # `python -m` shells of a package: the package's own layer
        out[".".join(parts)] = path
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    found: set[str] = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            test = node.test
            name = getattr(test, "id", None) or getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                for child in node.orelse:
                    self.visit(child)
                return
            self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:
            found.update(a.name for a in node.names if a.name.split(".")[0] == "ikml")

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.level == 0 and node.module and node.module.split(".")[0] == "ikml":
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    found.add(full if full in modules else node.module)

    Visitor().visit(ast.parse(path.read_text()))
    return found


def _layer(module: str) -> int:
    best, best_len = None, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best


def test_every_module_has_a_layer_and_imports_none_above_it():
    modules = _modules()
    upward = []
    for name, path in modules.items():
        for target in _imports(path, modules):
            if _layer(target) > _layer(name):
                upward.append(f"{name} (layer {_layer(name)}) imports {target} ({_layer(target)})")
    assert not upward, "\n".join(sorted(upward))


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = {name: _imports(path, modules) & set(modules) for name, path in modules.items()}
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    # a package's __init__ importing its own modules is how it re-exports them, not a cycle
    real = [c for c in cycles if not _only_package_reexports(c)]
    assert not real, "\n".join(real)


def _only_package_reexports(cycle: str) -> bool:
    hops = cycle.split(" -> ")
    return all(b.startswith(a + ".") or a.startswith(b + ".") for a, b in itertools.pairwise(hops))


def test_the_walk_sees_lazy_imports_and_skips_type_checking(tmp_path):
    path = tmp_path / "m.py"
    path.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from ikml.api import solve\n"
        "def f():\n    from ikml.solvers import Pipeline\n"
    )
    found = _imports(path, _modules())
    assert found == {"ikml.solvers"}
