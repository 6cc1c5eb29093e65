"""The import structure of the package, read from the source (ast): no import circle among the modules, no
module but the hot path's that pulls in every compiled kernel, and a command line that imports nothing heavy.

An import inside a function counts for the circles (it runs when the function does) but not for what a
module pulls in at its own import; an import under `if TYPE_CHECKING:` counts for neither.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "edge_pred"
KERNELS = {"edge_pred.kernels.lanes", "edge_pred.kernels.agents", "edge_pred.kernels.map_frame"}
# The hot path needs all three (lane lookup, features, output paths): its stages and what builds them.
HOT_PATH = {"edge_pred.runtime.pipeline.stages", "edge_pred.runtime.pipeline.build"}
HEAVY = ("numpy", "numba", "onnxruntime", "zenoh", "torch", "shapely", "pyarrow")


def module_names() -> dict[str, Path]:
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(REPO).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


MODULES = module_names()


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    return {id(node) for block in ast.walk(tree)
            if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test) for node in ast.walk(block)}


def imports_of(module: str, top_level_only: bool) -> set[str]:
    """The edge_pred modules that `module` imports (`from a import b` names module a.b where there is one)."""
    tree = ast.parse(MODULES[module].read_text())
    skip = _type_checking_nodes(tree)
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "edge_pred"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "edge_pred":
            found |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODULES else node.module for a in node.names}
    return found - {module}


def with_parents(module: str) -> set[str]:
    """A module and the packages Python imports first to reach it."""
    parts = module.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts) + 1)}


def import_time_closure(module: str) -> set[str]:
    """Every edge_pred module that importing `module` runs."""
    seen, todo = set(), [module]
    while todo:
        current = todo.pop()
        for name in with_parents(current) - seen:
            seen.add(name)
            todo.extend(imports_of(name, top_level_only=True))
    return seen


def find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of the graph (its modules in order), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (circle := visit(nxt, path + [nxt])):
                return circle
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (circle := visit(start, [start])):
            return circle
    return None


def test_no_module_imports_another_that_imports_it_back():
    graph = {m: {i for i in imports_of(m, top_level_only=False) if i in MODULES} for m in MODULES}
    assert find_circle(graph) is None, " -> ".join(find_circle(graph) or [])


def test_the_circle_check_finds_a_circle_through_a_function_level_import():
    assert find_circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_circle({"a": {"b"}, "b": set()}) is None


def test_only_the_hot_path_pulls_in_every_kernel():
    assert KERNELS <= set(MODULES)
    every_kernel = {m for m in MODULES if KERNELS <= import_time_closure(m)}
    assert every_kernel == HOT_PATH


def test_each_kernel_module_is_pulled_in_by_its_consumer_alone():
    assert import_time_closure("edge_pred.maps") & KERNELS == {"edge_pred.kernels.lanes"}
    assert import_time_closure("edge_pred.features") & KERNELS == {"edge_pred.kernels.lanes", "edge_pred.kernels.agents"}
    assert import_time_closure("edge_pred.runtime.json_codec") & (KERNELS | {"edge_pred.kernels.paths"}) == {"edge_pred.kernels.paths"}
    for light in ("edge_pred.cli", "edge_pred.runtime.recorder", "edge_pred.runtime.messages", "edge_pred.runtime.config",
                  "edge_pred.export.manifest", "edge_pred.runtime.pipeline.records"):
        assert not import_time_closure(light) & KERNELS, light


def test_building_the_command_line_imports_no_heavy_library():
    """`edge-pred --help` builds every sub-command's parser; the sub-commands' modules load only to run."""
    script = ("import sys; from edge_pred.cli import build_parser; build_parser(); "
              f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
