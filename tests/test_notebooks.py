"""The stage notebooks as sources: a jupytext percent script read as a notebook, its parameters
cell as the one declaration of the stage's parameters, the context a notebook makes from it
(parameters, declared inputs, run settings) and what a notebook shows inline."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from figure_fixtures import cohort_inputs

from ssm_lib.pipeline.context import StageContext, UndeclaredInputError
from ssm_lib.pipeline.hashing import code_hash
from ssm_lib.pipeline.notebooks import (
    NotebookError,
    Parameter,
    load_notebook,
    notebook_parameters,
    parameters_cell,
    parse_parameters,
)
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.stages import RUN_SETTINGS, STAGES
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import show_failures, show_image

SOURCE = """# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A toy stage

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
n_xi: int = 100  # grid points around the vessel
tol: float = 1e-5  # tolerance: the help may say anything but an equals sign
name: str = "exact"  # a method
flag: bool = False  # a switch

# %%
print(n_xi)
"""


def test_a_percent_script_is_a_notebook_with_its_parameters_cell(tmp_path):
    """A .py percent source reads as a notebook: markdown and code cells, the parameters cell
    keeps its tag, the cells have stable ids (the same on every read), the kernelspec is kept
    and no jupytext metadata rides along into the executed copy."""
    path = tmp_path / "00_toy.py"
    path.write_text(SOURCE)
    nb = load_notebook(path)
    assert [c.cell_type for c in nb.cells] == ["markdown", "code", "code"]
    assert nb.cells[1].metadata["tags"] == ["parameters"]
    assert [c.id for c in nb.cells] == ["cell-00", "cell-01", "cell-02"]
    assert [c.id for c in load_notebook(path).cells] == [c.id for c in nb.cells]
    assert nb.metadata["kernelspec"]["name"] == "python3" and "jupytext" not in nb.metadata
    assert parameters_cell(path) == nb.cells[1].source


def test_parameters_are_read_with_types_defaults_and_help(tmp_path):
    """Each line `name: type = default  # help` gives a typed Parameter, in order."""
    path = tmp_path / "toy.py"
    path.write_text(SOURCE)
    assert notebook_parameters(path) == {
        "n_xi": Parameter("n_xi", int, 100, "grid points around the vessel"),
        "tol": Parameter(
            "tol", float, 1e-5, "tolerance: the help may say anything but an equals sign"
        ),
        "name": Parameter("name", str, "exact", "a method"),
        "flag": Parameter("flag", bool, False, "a switch"),
    }


@pytest.mark.parametrize(
    "line, message",
    [
        ("n_xi = 100  # grid points", "`n_xi = 100` is not a typed parameter; write it as"),
        ("n_xi: int = 100", "parameter n_xi has no help comment"),
        ("n_xi: list = []  # grid points", "parameter n_xi has type 'list'; a parameter is one of"),
        ("n_xi: int = 1.5  # grid points", "the default of n_xi is 1.5, not an int"),
        ("n_xi: float = 100  # grid points", "the default of n_xi is 100, not a float"),
        ("n_xi: int = f(3)  # grid points", "the default of n_xi must be a literal"),
        ("print(1)", "is not a typed parameter"),
        ("n_xi: int = 1  # a\nn_xi: int = 2  # b", "parameter n_xi is declared twice"),
    ],
)
def test_a_parameters_cell_that_is_not_typed_and_helped_is_refused(line, message):
    """Anything but `name: type = literal  # help` in a parameters cell is an error that says
    which line and how to write it (an unknown or untyped parameter must not pass silently)."""
    with pytest.raises(NotebookError, match=r"^nb.py, parameters cell, line [23]: ") as info:
        parse_parameters("# Parameters\n" + line, "nb.py, parameters cell")
    assert message in str(info.value)


def test_a_notebook_needs_exactly_one_parameters_cell(tmp_path):
    none = tmp_path / "none.py"
    none.write_text("# %%\nx: int = 1  # x\n")
    two = tmp_path / "two.py"
    two.write_text(SOURCE + '\n# %% tags=["parameters"]\ny: int = 2  # y\n')
    for path, n in ((none, 0), (two, 2)):
        with pytest.raises(
            NotebookError, match=f"has {n} cells tagged parameters: it needs exactly one"
        ):
            parameters_cell(path)


def test_the_code_hash_of_a_py_source_is_its_text(tmp_path):
    """A .py notebook source is hashed as its bytes: the same text, the same hash wherever it
    lies; one changed character (even in a comment) changes it."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text("x = 1\n")
    a, b = tmp_path / "a.py", tmp_path / "other" / "b.py"
    b.parent.mkdir()
    a.write_text(SOURCE)
    b.write_text(SOURCE)
    assert code_hash(a, pkg) == code_hash(b, pkg)
    b.write_text(SOURCE.replace("# a method", "# the method"))
    assert code_hash(a, pkg) != code_hash(b, pkg)


def test_jupyterlab_saves_a_stage_source_back_as_it_was(tmp_path):
    """Opened and saved by jupytext's contents manager (what JupyterLab uses, with the settings
    of notebooks/jupytext.toml), every stage source comes back byte for byte and no .ipynb is
    written beside it; an edited cell is saved into the .py, which is what `ssm run` runs."""
    import shutil

    from jupytext import TextFileContentsManager

    folder = tmp_path / "notebooks"
    shutil.copytree(STAGES["cohort"].path.parent, folder)
    cm = TextFileContentsManager(root_dir=str(folder))
    for stage in STAGES.values():
        before = (folder / stage.notebook).read_bytes()
        model = cm.get(stage.notebook, content=True, type="notebook")
        cm.save({"type": "notebook", "format": "json", "content": model["content"]}, stage.notebook)
        assert (folder / stage.notebook).read_bytes() == before, stage.notebook
    assert not list(folder.glob("*.ipynb"))
    nb = cm.get("08_align.py", content=True, type="notebook")["content"]
    cell = next(c for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    cell.source = cell.source.replace("max_iter: int = 100", "max_iter: int = 7")
    cm.save({"type": "notebook", "format": "json", "content": nb}, "08_align.py")
    assert "max_iter: int = 7  # iterations at most" in (folder / "08_align.py").read_text()
    assert notebook_parameters(folder / "08_align.py")["max_iter"].default == 7


# --------------------------------------------------------------------------- the context
def _namespace(stage, **own):
    return {**RUN_SETTINGS, **STAGES[stage].parameters, **own}


def test_the_context_of_a_notebook_has_its_parameters_and_run_settings():
    """from_notebook takes the stage's own parameters from the notebook's variables (the
    recorded parameters: no hand-written dict), its declared inputs from the stage table, and
    the per-sample settings as map_samples' keyword arguments."""
    ns = _namespace("remesh", n_xi=64, workers=0, max_failures=3, other=1)
    ctx = StageContext.from_notebook("remesh", ns)
    assert ctx.parameters == {"n_xi": 64, "n_eta": 100, "landmarks": "ostia"}
    assert ctx.inputs == ("gsdf",)
    assert ctx.parallel == {"workers": 0, "scheduler": None, "max_failures": 3}
    assert StageContext.from_notebook("cohort", _namespace("cohort")).parallel == {
        "workers": 2,
        "scheduler": None,
        "max_failures": None,
    }
    with pytest.raises(NameError, match="stage remesh: the notebook defines no landmarks"):
        StageContext.from_notebook("remesh", {k: v for k, v in ns.items() if k != "landmarks"})


def _square(job):
    if job < 0:
        raise ValueError("negative")
    return job * job


def test_the_context_maps_samples_with_its_settings():
    """ctx.map_samples runs a per-sample job with the run's settings, the failures named by
    the stage."""
    ctx = StageContext("gsdf", workers=0)
    done, failed = ctx.map_samples(_square, {"a": 2, "b": -1}, progress=False)
    assert done == {"a": 4} and failed == {"b": "[gsdf] b: ValueError: negative"}


@pytest.fixture
def registry_with_two_entries(tmp_path):
    reg = Registry(tmp_path / "reg")
    ids = {}
    for stage in ("cohort", "align"):
        with reg.writer(stage, parameters={}, inputs={}, code_hash="x") as w:
            w.write_dataset("data", xr.Dataset({"v": ("s", np.arange(2.0))}))
        reg.set_ref(stage, "latest", w.entry.id)
        ids[stage] = w.entry.id
    return reg, ids


def test_only_declared_inputs_can_be_read(registry_with_two_entries):
    """Under `ssm run` (input ids given) a notebook reads its inputs by the run's ids and no
    other stage; with the stage table's inputs (from_notebook) the rule holds when run by hand
    too; a context made by hand with nothing declared reads any latest entry."""
    reg, ids = registry_with_two_entries
    ctx = StageContext("pca", str(reg.root), "", f'{{"align": "{ids["align"]}"}}')
    assert ctx.entry("align").id == ids["align"]
    with pytest.raises(
        UndeclaredInputError,
        match="^stage pca read cohort, which is not a declared input: add it to the stage table",
    ):
        ctx.load("cohort")
    explorer = StageContext.from_notebook(
        "explorer", _namespace("explorer", registry_dir=str(reg.root))
    )
    assert explorer.entry("align").id == ids["align"]  # latest, by hand
    with pytest.raises(UndeclaredInputError, match="stage explorer read cohort"):
        explorer.entry("cohort")
    assert StageContext("pca", str(reg.root)).entry("cohort").id == ids["cohort"]
    pca = StageContext.from_notebook("pca", _namespace("pca", registry_dir=str(reg.root)))
    assert pca.load("cohort")["v"].values.tolist() == [0.0, 1.0]


# --------------------------------------------------------------------------- inline display
def test_show_figures_writes_displays_and_says_what_it_skipped(tmp_path, capsys):
    """The figures that the inputs allow are written (PNG only) and displayed as previews, each
    announced by its id and title; one whose input is missing is announced as skipped with the
    reason."""
    inputs = cohort_inputs(n_samples=3, n_xi=16, n_eta=20)
    shown = []
    records = show_figures(
        {"pca": inputs["pca"]}, ["fig3_26", "fig3_32"], tmp_path / "figs", show=shown.append
    )
    assert [r["id"] for r in records] == ["fig3_26", "fig3_32"]
    assert (tmp_path / "figs" / "fig3_26.png").is_file()
    assert not list((tmp_path / "figs").glob("*.html"))
    import io

    from PIL import Image

    assert len(shown) == 1 and shown[0].filename is None  # a preview of the 1400 x 1000 figure
    with Image.open(io.BytesIO(shown[0].data)) as preview:
        assert preview.size == (900, 643)
    out = capsys.readouterr().out
    assert out.startswith("fig3_26 Variance") and "fig3_32 skipped:" in out


def test_a_linked_image_is_a_reference_below_the_notebook():
    """show_linked_image keeps an <img> that names the picture relative to the notebook (no
    picture data), at the asked width; an absolute path, or one that climbs out of the
    notebook's folder, is refused."""
    from ssm_lib.viz.notebook import show_linked_image

    shown = []
    assert show_linked_image("figures/fig3_5.png", width=700, show=shown.append) is None
    assert shown[0].data == '<img src="figures/fig3_5.png" width="700" alt="fig3_5.png">'
    for bad in ("/tmp/fig.png", "../other/fig.png", "figures/../../x.png"):
        with pytest.raises(ValueError, match="below the notebook"):
            show_linked_image(bad, show=shown.append)
    assert len(shown) == 1


def test_show_image_and_show_failures(tmp_path, capsys):
    """show_image displays a preview and returns nothing (no run path lands in the executed
    notebook): a picture wider than the width it is shown at is embedded at that width (a
    1200 x 600 picture shown at 300 px: 300 x 150; at the default, 900 x 450), a narrower one
    at its own, in a palette of at most 256 colours over white (a transparent pixel comes out
    white, a flat colour as it was); show_failures gives the error table, or says that no
    sample failed."""
    import io

    from PIL import Image

    from ssm_lib.viz.notebook import PREVIEW_WIDTH

    shown = []
    png, small = tmp_path / "a.png", tmp_path / "b.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (600, 1200, 3), dtype=np.uint8)).save(png)
    rgba = np.zeros((100, 200, 4), dtype=np.uint8)
    rgba[:, :100] = (200, 30, 40, 255)  # left half opaque red, right half transparent
    Image.fromarray(rgba).save(small)
    assert show_image(png, width=300, show=shown.append) is None
    show_image(small, width=300, show=shown.append)
    show_image(png, show=shown.append)
    sizes = []
    for s in shown:
        assert s.filename is None
        with Image.open(io.BytesIO(s.data)) as embedded:
            assert embedded.mode == "P" and len(embedded.getcolors(256)) <= 256
            sizes.append(embedded.size)
            if embedded.size == (200, 100):
                px = np.asarray(embedded.convert("RGB"))
                assert (px[:, :100] == (200, 30, 40)).all() and (px[:, 100:] == 255).all()
    assert sizes == [(300, 150), (200, 100), (PREVIEW_WIDTH, PREVIEW_WIDTH // 2)]
    assert len(shown[0].data) < png.stat().st_size / 8
    table = show_failures({"s1": "[gsdf] s1: no ostium"})
    assert table.to_dict() == {"error": {"s1": "[gsdf] s1: no ostium"}}
    assert show_failures({}) is None and capsys.readouterr().out == "no sample failed\n"
