"""Tests of ssm_lib.pipeline.hashing: a stage's code hash covers its notebook, the ssm_lib modules
it imports (the import graph, read with ast) and the versions of the distributions they import;
an edit re-runs only the stages that import what was edited, and those after them."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import shutil
from pathlib import Path

import pytest

from ssm_lib.pipeline.hashing import (
    ImportGraph,
    changes,
    code_hash,
    notebook_code,
    stage_code,
)
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import plan, resolve_parameters, status
from ssm_lib.pipeline.stages import STAGE_NAMES, STAGES

PACKAGE = Path(__file__).resolve().parents[1] / "ssm_lib"


def _ipynb(path: Path, *sources: str) -> Path:
    cells = [
        {"cell_type": "code", "metadata": {}, "execution_count": None, "outputs": [], "source": src}
        for src in sources
    ]
    path.write_text(
        json.dumps({"cells": cells, "metadata": {}, "nbformat": 4, "nbformat_minor": 5})
    )
    return path


@pytest.fixture
def toy_package(tmp_path):
    """pkg/: a package with subpackages, a relative import, an import inside a function, a
    submodule imported by name and a module nobody imports."""
    files = {
        "__init__.py": '"""pkg."""\n',
        "a/__init__.py": '"""a."""\nfrom .b import B\n',
        "a/b.py": '"""b."""\nimport numpy as np\nB = 1\n',
        "a/c.py": '"""c."""\n\n\ndef f():\n    import yaml\n    from pkg.d import e\n',
        "d/__init__.py": '"""d."""\n',
        "d/e.py": '"""e."""\nimport json\nimport not_a_distribution_xyz\n',
        "lonely.py": '"""lonely."""\nimport scipy\n',
    }
    for rel, text in files.items():
        (tmp_path / "pkg" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "pkg" / rel).write_text(text)
    return tmp_path / "pkg"


def test_the_closure_follows_imports_through_functions_submodules_and_inits(toy_package):
    """``from pkg.a import c`` loads pkg, pkg.a (which imports .b) and the submodule c, whose
    function imports pkg.d.e (with pkg.d on the way); lonely.py is not reached. The third-party
    names are those imported anywhere in the closure, the stdlib left out."""
    graph = ImportGraph(toy_package)
    modules, third = graph.closure(["import os\nfrom pkg.a import c\n"])
    assert modules == ["pkg", "pkg.a", "pkg.a.b", "pkg.a.c", "pkg.d", "pkg.d.e"]
    assert third == ["not_a_distribution_xyz", "numpy", "yaml"]


def test_packages_are_distributions_with_versions(toy_package, tmp_path):
    """Top-level names map to distributions (yaml -> PyYAML); an unknown one is kept with None."""
    code = stage_code(_ipynb(tmp_path / "nb.ipynb", "from pkg.a import c\n"), toy_package)
    assert code.packages == {
        "PyYAML": importlib.metadata.version("PyYAML"),
        "not_a_distribution_xyz": None,
        "numpy": importlib.metadata.version("numpy"),
    }
    assert list(code.packages) == sorted(code.packages)
    assert list(code.modules) == ["pkg", "pkg.a", "pkg.a.b", "pkg.a.c", "pkg.d", "pkg.d.e"]


def test_only_an_imported_module_changes_the_hash(toy_package, tmp_path):
    nb = _ipynb(tmp_path / "nb.ipynb", "%matplotlib inline\nfrom pkg.a import c\n")
    h0 = code_hash(nb, toy_package)
    (toy_package / "lonely.py").write_text('"""lonely."""\nimport scipy  # a comment\n')
    assert code_hash(nb, toy_package) == h0
    (toy_package / "d" / "e.py").write_text('"""e."""\nimport json  # a comment\n')
    assert code_hash(nb, toy_package) != h0


def test_a_percent_script_counts_by_its_bytes(toy_package, tmp_path):
    """A notebook kept as a jupytext percent script (.py) is hashed by its bytes (a comment
    changes it) and its imports are followed like a notebook's."""
    nb = tmp_path / "nb.py"
    nb.write_text("# %% [markdown]\n# A stage\n\n# %%\nfrom pkg.d import e\n")
    digest, sources = notebook_code(nb)
    code = stage_code(nb, toy_package)
    assert list(code.modules) == ["pkg", "pkg.d", "pkg.d.e"] and code.notebook == "nb.py"
    nb.write_text(nb.read_text() + "# a comment\n")
    assert notebook_code(nb)[0] != digest and code_hash(nb, toy_package) != code.hash


def test_gsdf_stage_imports_its_algorithms_and_align_no_viz():
    """The gsdf notebook reaches the geodesics and the GSDF through its step module, with the
    package __init__ modules on the way; it also imports viz.figures (it writes its figures), not
    the trame app. The align notebook imports no viz module and not the GSDF."""
    gsdf = stage_code(STAGES["gsdf"].path).modules
    assert {
        "ssm_lib",
        "ssm_lib.geometry",
        "ssm_lib.pipeline",
        "ssm_lib.pipeline.steps",
        "ssm_lib.pipeline.steps.gsdf",
        "ssm_lib.geometry.gsdf",
        "ssm_lib.geometry.geodesics",
        "ssm_lib.viz.figures",
    } <= set(gsdf)
    assert "ssm_lib.viz.explore_app" not in gsdf and "ssm_lib.cli" not in gsdf
    align = stage_code(STAGES["align"].path).modules
    assert not [m for m in align if m.startswith("ssm_lib.viz")]
    assert "ssm_lib.geometry.gsdf" not in align and "ssm_lib.shape.align" in align


# --------------------------------------------------------------------------- the acceptance test
@pytest.fixture
def copy(tmp_path):
    """ssm_lib and notebooks/ copied into tmp_path, and the stage table pointing at the copy."""
    root = Path(__file__).resolve().parents[1]
    shutil.copytree(
        root / "ssm_lib", tmp_path / "ssm_lib", ignore=shutil.ignore_patterns("__pycache__")
    )
    nbs = STAGES["cohort"].path.parent
    shutil.copytree(nbs, tmp_path / "notebooks", ignore=shutil.ignore_patterns("__pycache__"))
    stages = {
        n: dataclasses.replace(s, notebook=str(tmp_path / "notebooks" / s.path.name))
        for n, s in STAGES.items()
    }
    params = resolve_parameters({}, stages)

    def planned():
        return {p.stage.name: p for p in plan(params, None, stages, tmp_path / "ssm_lib")}

    return tmp_path / "ssm_lib", stages, params, planned


def _comment(path: Path) -> None:
    path.write_text(path.read_text() + "# a comment\n")


def _diff(before, after, attr):
    return [n for n in before if getattr(before[n], attr) != getattr(after[n], attr)]


def test_a_comment_reruns_only_the_stages_that_import_it(copy):
    """In a copy of the package: a comment in a viz module re-runs only the stages that draw
    (figures, explorer), whose products are pictures: viz/fig_model.py is reached by figures
    alone, viz/explorer.py by both. The other notebooks show quick looks drawn with viz, but
    their ids cover only the code that makes their data; what viz they reach is recorded as
    views. A comment in the trame app (no stage imports it) changes nothing (nor any id); one in
    geometry/gsdf.py changes the gsdf stage's code hash only, and the ids of gsdf..explorer,
    none before."""
    pkg, stages, params, planned = copy
    before = planned()
    assert list(before) == list(STAGE_NAMES)
    at = STAGE_NAMES.index("gsdf")
    upstream, downstream = list(STAGE_NAMES[:at]), list(STAGE_NAMES[at:])
    assert upstream[-2:] == ["scale", "vessels"]
    closures = {n: set(p.code.modules) for n, p in before.items()}
    drawing = [n for n, s in stages.items() if s.draws]
    assert drawing == ["figures", "explorer"]
    assert {
        n for n, mods in closures.items() if any(m.startswith("ssm_lib.viz") for m in mods)
    } == set(drawing)
    assert {n for n, mods in closures.items() if "ssm_lib.viz.fig_model" in mods} == {"figures"}
    shown = {n for n, p in before.items() if "ssm_lib.viz.fig_model" in p.code.views}
    assert shown == {
        "parent",
        "parameterize",
        "branches",
        "scale",
        "gsdf",
        "remesh",
        "pca",
        "metrics",
        "reconstruct",
    }  # they show figures (the per-sample stages, of the parts they computed)
    assert {n for n, mods in closures.items() if "ssm_lib.geometry.gsdf" in mods} == {"gsdf"}

    _comment(pkg / "viz" / "fig_model.py")
    after = planned()
    assert _diff(before, after, "code_hash") == ["figures"]
    assert _diff(before, after, "id") == ["figures"]  # explorer does not read figures
    changed = {
        m
        for m, h in after["figures"].code.modules.items()
        if before["figures"].code.modules[m] != h
    }
    assert changed == {"ssm_lib.viz.fig_model"}
    assert after["pca"].code.views != before["pca"].code.views  # recorded, not hashed

    before = after
    _comment(pkg / "viz" / "explorer.py")
    after = planned()
    assert _diff(before, after, "code_hash") == drawing
    assert _diff(before, after, "id") == drawing

    before = after
    _comment(pkg / "viz" / "explore_app.py")
    after = planned()
    assert _diff(before, after, "id") == []

    _comment(pkg / "geometry" / "gsdf.py")
    after = planned()
    assert _diff(before, after, "code_hash") == ["gsdf"]
    assert _diff(before, after, "id") == downstream
    assert all(after[n].id == before[n].id for n in upstream)


def test_status_names_the_changed_module(copy, tmp_path):
    """A cohort entry written with its code record, then a comment in a module the cohort's
    notebook imports: status says the code changed and names that module."""
    pkg, stages, params, planned = copy
    reg = Registry(tmp_path / "registry")
    p = planned()["cohort"]
    with reg.writer(
        "cohort",
        p.id,
        parameters=p.parameters,
        inputs=p.inputs,
        code_hash=p.code_hash,
        code=p.code.record(),
    ) as w:
        (w.path / "out.txt").write_text("x")
    reg.set_ref("cohort", "latest", p.id)
    assert reg.entry("cohort", p.id).meta["code"]["modules"] == p.code.modules
    assert status(params, registry=reg, stages=stages, package_dir=pkg)[0] == (
        "cohort",
        "fresh",
        p.id,
    )
    _comment(pkg / "errors.py")
    name, state, why = status(params, registry=reg, stages=stages, package_dir=pkg)[0]
    assert (name, state) == ("cohort", "stale")
    # stage 00 also says how many of its samples are stored (none: the copy never ran)
    assert why.endswith("; code changed (the notebook or a module it imports: ssm_lib.errors)")


def test_changes_names_notebook_modules_and_versions(toy_package, tmp_path):
    """What status names: the notebook, each module changed, added or dropped, and each
    distribution whose version differs; nothing when the old entry recorded no code."""
    nb = _ipynb(tmp_path / "nb.ipynb", "from pkg.a import c\n")
    old = stage_code(nb, toy_package).record()
    old["packages"]["numpy"] = "0.0.1"
    _ipynb(nb, "from pkg.a import b\n")
    new = stage_code(nb, toy_package)
    assert changes(old, new) == [
        "nb.ipynb",
        "pkg.a.c",
        "pkg.d",
        "pkg.d.e",
        f"PyYAML {importlib.metadata.version('PyYAML')} -> None",
        f"numpy 0.0.1 -> {importlib.metadata.version('numpy')}",
    ]
    assert changes(None, new) == []
