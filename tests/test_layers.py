"""The package's modules import one way: no import cycle, lazy imports inside functions
included (docs: the layers run from constants and geometry up to the pipeline and CLI)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "inttrajsim"


def imports() -> dict[str, set[str]]:
    modules = {path.stem for path in PACKAGE.glob("*.py")}
    graph = {}
    for path in PACKAGE.glob("*.py"):
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                found |= ({node.module.split(".")[0]} if node.module
                          else {alias.name for alias in node.names})
        graph[path.stem] = found & modules - {path.stem}
    return graph


def test_no_import_cycle():
    graph, done, cycles = imports(), set(), []

    def visit(module: str, path: list[str]) -> None:
        for dep in sorted(graph[module]):
            if dep in path:
                cycles.append(" -> ".join(path[path.index(dep):] + [dep]))
            elif dep not in done:
                visit(dep, path + [dep])
        done.add(module)

    for module in sorted(graph):
        visit(module, [module])
    assert not cycles, f"import cycles: {cycles}"


#: docs/DESIGN.md section 11, bottom first: a module may import from its own layer and below.
LAYERS = (
    ("__init__", "errors", "constants", "provenance", "scales", "registry", "fileio", "geometry"),
    ("scenario", "intersection_map", "links", "routes", "footprints"),
    ("features", "recording"),
    ("sumo_run", "groundtruth", "dataset"),
    ("models", "options", "checkpoint", "penalties", "perturbation", "open_loop", "recipe",
     "train"),
    ("driver_base", "safety", "model_driver", "drivers", "closed_loop"),
    ("metrics", "outcomes", "macro", "ssm", "realism", "tables", "evaluation",
     "exam"),
    ("intervals", "what_if", "figures"),
    ("pipeline", "sweep", "notebook", "api", "cli"),
)


def test_every_module_has_a_layer_and_imports_only_downwards():
    graph = imports()
    layer = {m: i for i, names in enumerate(LAYERS) for m in names}
    assert set(graph) == set(layer), "update LAYERS (and docs/DESIGN.md section 11)"
    upward = [f"{m} (layer {layer[m]}) imports {d} (layer {layer[d]})"
              for m, deps in graph.items() for d in deps if layer[d] > layer[m]]
    assert not upward, upward
