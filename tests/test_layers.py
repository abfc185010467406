"""The house in layers: who may import whom, read from the sources (ast), with no import cycles.

- ``geometry`` and ``shape`` (the algorithms) import the scientific stack and each other only:
  never the pipeline, the registry, the data model's dataset builders (``io``), the pictures
  (``viz``), the CLI, or a notebook's machinery.
- ``viz`` draws from datasets: it never imports the pipeline (nor the registry in it) or the CLI.
- ``io`` (files and the data model) never imports the pipeline, viz or the CLI.
- ``synthetic`` (the independent oracle) imports no ``ssm_lib`` layer but geometry.
- ``cfd`` (simulation cases) imports geometry and shape, the scientific stack and gmsh only.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ssm_lib"

#: third-party packages each layer may import (its own package and ssm_lib.errors always)
SCIENTIFIC = {"numpy", "scipy", "pyvista", "vtk", "vtkmodules"}
ALLOWED_THIRD_PARTY = {
    # geodesics, the VMTK route, robust mesh booleans (manifold3d: whole-aorta surfaces) and
    # mesh decimation (fast_simplification: surfaces of label maps)
    "geometry": SCIENTIFIC
    | {"pygeodesic", "potpourri3d", "vmtk", "manifold3d", "fast_simplification"},
    # the estimator's manners are scikit-learn's; its learned arrays are also an xarray Dataset
    "shape": SCIENTIFIC | {"sklearn", "xarray"},
    # simulation cases: volume meshes with gmsh
    "cfd": SCIENTIFIC | {"gmsh"},
}
#: ssm_lib layers each layer may import
ALLOWED_LAYERS = {
    "geometry": {"geometry", "errors"},
    "shape": {"shape", "geometry", "errors"},
    "synthetic": {"synthetic", "geometry", "errors"},
    "cfd": {"cfd", "shape", "geometry", "errors"},
    "io": {"io", "geometry", "shape", "errors"},
    "viz": {"viz", "io", "geometry", "shape", "errors"},
}
STDLIB_OK = {
    "__future__",
    "abc",
    "collections",
    "contextlib",
    "dataclasses",
    "functools",
    "itertools",
    "math",
    "typing",
    "warnings",
    "time",
    "json",
    "os",
    "sys",
    "re",
    "multiprocessing",
    "pathlib",
    "tempfile",
    "signal",
    "traceback",
    "queue",
    "concurrent",
    "logging",
    "subprocess",
    "shutil",
    "textwrap",
    "enum",
    "hashlib",
}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file, also inside functions."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out += [(node.lineno, node.module)]
            if node.module == "ssm_lib":  # from ssm_lib import geometry
                out += [(node.lineno, f"ssm_lib.{a.name}") for a in node.names]
    return out


def layer_of(path: Path, package: Path = PACKAGE) -> str:
    rel = path.relative_to(package)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def violations(package: Path = PACKAGE) -> list[str]:
    """Every import that breaks the rule, as ``file:line imports module (layer rule)``."""
    bad = []
    for path in sorted(package.rglob("*.py")):
        layer = layer_of(path, package)
        for line, module in _imports(path):
            top = module.split(".")[0]
            where = f"{path.relative_to(package.parent)}:{line} imports {module}"
            if top == "ssm_lib":
                parts = module.split(".")
                target = parts[1] if len(parts) > 1 else "ssm_lib"
                if layer in ALLOWED_LAYERS and target not in ALLOWED_LAYERS[layer]:
                    bad.append(
                        f"{where} ({layer} may import only "
                        f"{', '.join(sorted(ALLOWED_LAYERS[layer]))})"
                    )
            elif (
                layer in ALLOWED_THIRD_PARTY
                and top not in ALLOWED_THIRD_PARTY[layer]
                and top not in STDLIB_OK
            ):
                bad.append(
                    f"{where} ({layer} may import only "
                    f"{', '.join(sorted(ALLOWED_THIRD_PARTY[layer]))} and the stdlib)"
                )
    return bad


def _module_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the ssm_lib modules it imports at module level (what a cycle is made of)."""
    graph: dict[str, set[str]] = {}
    names = {
        ".".join(p.relative_to(package.parent).with_suffix("").parts).removesuffix(".__init__")
        for p in package.rglob("*.py")
    }
    for path in package.rglob("*.py"):
        mod = ".".join(path.relative_to(package.parent).with_suffix("").parts).removesuffix(
            ".__init__"
        )
        deps = set()
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                cands = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                cands = [a.name for a in node.names]
            else:
                continue
            deps |= {c for c in cands if c in names and c != mod}
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles among module-level imports (each as the list of modules around it)."""
    found, state, stack = [], {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                found.append(stack[stack.index(d) :] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return found


def test_the_layers_import_only_what_they_may():
    """No geometry or shape module imports the pipeline, the registry, io, viz or the CLI; viz
    imports no pipeline; io imports no pipeline. The message names each offending import."""
    assert violations() == []


def test_the_rule_names_a_planted_forbidden_import(tmp_path):
    """The rule is live: a geometry module that imports the registry, and a viz module that
    imports the pipeline, are each reported with their file, line and the rule they break."""
    pkg = tmp_path / "ssm_lib"
    (pkg / "geometry").mkdir(parents=True)
    (pkg / "viz").mkdir()
    (pkg / "geometry" / "bad.py").write_text(
        "import numpy as np\n\n\ndef f():\n    from ssm_lib.pipeline.registry import Registry\n"
    )
    (pkg / "viz" / "bad.py").write_text("from ssm_lib.pipeline import runner\nimport xarray\n")
    (pkg / "geometry" / "worse.py").write_text("import xarray as xr\n")
    assert violations(pkg) == [
        "ssm_lib/geometry/bad.py:5 imports ssm_lib.pipeline.registry (geometry may import "
        "only errors, geometry)",
        "ssm_lib/geometry/worse.py:1 imports xarray (geometry may import only "
        "fast_simplification, manifold3d, numpy, potpourri3d, pygeodesic, pyvista, scipy, vmtk, "
        "vtk, vtkmodules and the stdlib)",
        "ssm_lib/viz/bad.py:1 imports ssm_lib.pipeline (viz may import only errors, geometry, "
        "io, shape, viz)",
    ]


def test_no_import_cycles():
    """Module-level imports form no cycle (``centerline`` and ``ends`` used to import each
    other)."""
    assert cycles(_module_graph()) == []


@pytest.mark.parametrize(
    "graph, expected",
    [
        ({"a": {"b"}, "b": {"a"}}, [["a", "b", "a"]]),
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ],
)
def test_the_cycle_finder_finds_cycles(graph, expected):
    assert cycles(graph) == expected


def test_every_module_says_what_it_is_for():
    """Each module of the package opens with a docstring (its job in one line)."""
    missing = [
        str(p.relative_to(PACKAGE))
        for p in sorted(PACKAGE.rglob("*.py"))
        if not ast.get_docstring(ast.parse(p.read_text(encoding="utf-8")))
    ]
    assert missing == []
