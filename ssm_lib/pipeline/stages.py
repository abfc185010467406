"""The pipeline's stage table: one place that declares every stage's notebook, inputs,
parameters (with defaults) and output. The runner (:mod:`ssm_lib.pipeline.runner`) reads only this.

Each stage's parameters are declared once, in its notebook's parameters cell
(``notebooks/NN_stage.py``, a jupytext percent script): the table reads their names, typed
defaults and help from there, apart from the run settings every notebook also declares."""

from __future__ import annotations

import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ssm_lib.pipeline.notebooks import notebook_parameters
from ssm_lib.pipeline.steps import cohort


def notebooks_dir() -> Path:
    """The folder of the stage notebooks: in an installed package the package data
    ``ssm_lib/notebooks/`` (pyproject maps the repository's top-level ``notebooks/`` to
    ``ssm_lib.notebooks``), in a source tree (an editable install, or ``PYTHONPATH``) the
    ``notebooks/`` beside the ``ssm_lib`` folder in use, so code and notebooks always come from
    the same tree."""
    package = Path(str(importlib.resources.files("ssm_lib")))
    installed = package / "notebooks"
    return installed if installed.is_dir() else package.parent / "notebooks"


NOTEBOOKS = notebooks_dir()

#: every stage of the method in pipeline order (DESIGN.md); the names are the registry's folders,
#: ``--until`` values and the ``stage`` of ``-p stage.name=value``.
STAGE_NAMES = (
    "cohort",
    "parent",
    "parameterize",
    "branches",
    "scale",
    "vessels",
    "gsdf",
    "remesh",
    "align",
    "pca",
    "metrics",
    "reconstruct",
    "generate",
    "figures",
    "explorer",
    "cases",
)

#: parameters every notebook takes from the runner; they are not part of an entry's identity.
#: (Help comments in a parameters cell must not contain "=": papermill cannot parse them.)
RUN_SETTINGS = {
    "registry_dir": "",  # the registry folder (empty: $SSM_REGISTRY or ./registry)
    "output_dir": "",  # the temporary folder of the entry, set by `ssm run` (empty: scratch)
    "input_ids": "{}",  # JSON {input stage: entry id}, set by `ssm run` ({}: latest)
    "workers": 2,  # local dask workers for per-sample work (0: in this process)
    "scheduler": "",  # address of an existing dask scheduler (empty: a local cluster)
    "max_failures": -1,  # stop when more samples fail (-1: no limit)
}


@dataclass(frozen=True)
class Stage:
    """One stage: its notebook (in ``notebooks/``), the stages it reads, its parameters with
    defaults, what it writes, whether its product is pictures (``draws``), and an optional fingerprint of external inputs (a cohort folder's
    content hash) that enters the entry id beside the parameters. ``help`` holds each
    parameter's help comment (:func:`declared_stage` reads both from the notebook)."""

    name: str
    notebook: str
    inputs: tuple[str, ...]
    parameters: dict
    output: str
    fingerprint: Callable[[dict], dict] | None = field(default=None, compare=False)
    publish: tuple[str, ...] = ()  # files or folders of the entry that `ssm run` copies to reports/
    draws: bool = False  # its product is pictures: its code hash follows ssm_lib.viz (hashing.py)
    help: dict = field(default_factory=dict, compare=False)  # parameter name -> help comment
    # Per-sample stage: each sample's result is a part keyed by its own inputs
    # (ssm_lib.pipeline.parts), reused when only other samples changed. ``key_ignores``: the
    # parameters a sample's key leaves out because the sample's own input hash covers them.
    per_sample: bool = False
    key_ignores: tuple[str, ...] = ()
    # stage 00: {sample: hash of its input} from the parameters; a per-sample stage that pools
    # the cohort with these parameters (its keys then hold the pooled value, known only at run)
    sources: Callable[[dict], dict] | None = field(default=None, compare=False)
    pools: Callable[[dict], bool] | None = field(default=None, compare=False)

    def salt(self, parameters: dict, code_hash: str) -> str:
        """The stage's share of its sample keys (:func:`ssm_lib.pipeline.parts.stage_salt`)."""
        from ssm_lib.pipeline.parts import stage_salt

        own = {k: v for k, v in parameters.items() if k not in self.key_ignores}
        return stage_salt(self.name, own, code_hash)

    @property
    def path(self) -> Path:
        p = Path(self.notebook)
        return p if p.is_absolute() else NOTEBOOKS / p


def declared_stage(name: str, notebook: str, inputs: tuple[str, ...], output: str, **kw) -> Stage:
    """A stage whose parameters are those its notebook's parameters cell declares, without
    the run settings (:data:`RUN_SETTINGS`)."""
    path = NOTEBOOKS / notebook
    declared = notebook_parameters(path)
    own = {n: p for n, p in declared.items() if n not in RUN_SETTINGS}
    return Stage(
        name,
        notebook,
        inputs,
        {n: p.default for n, p in own.items()},
        output,
        help={n: p.help for n, p in own.items()},
        **kw,
    )


STAGES: dict[str, Stage] = {
    s.name: s
    for s in [
        declared_stage(
            "cohort",
            "00_cohort.py",
            (),
            "data: opened meshes (ragged); ends: vessel ends; truth: synthetic ground truth",
            fingerprint=lambda p: cohort.source_fingerprint(p["source"]),
            per_sample=True,
            # a sample's key holds its file's hash, or its generator parameters
            key_ignores=("source", "n_synthetic", "seed", "grid_mm"),
            sources=lambda p: cohort.cohort_items(**p)[2],
        ),
        declared_stage(
            "parent",
            "01_parent.py",
            ("cohort",),
            "data: filled parents; holes: parents with holes; loops: ostium loops; "
            "centerlines: parent centerlines; branch_centerlines: arch-branch centerlines",
            per_sample=True,
        ),
        declared_stage(
            "parameterize",
            "02_parameterize.py",
            ("parent",),
            "data: filled parents with xi, eta and the folded-triangle counts",
            per_sample=True,
        ),
        declared_stage(
            "branches",
            "03_branches.py",
            ("parent", "parameterize"),
            "loops: ostium loops on the filled parent with xi, eta",
            per_sample=True,
        ),
        declared_stage(
            "scale",
            "04_scale.py",
            ("parent", "parameterize", "branches", "cohort"),
            "data: scaled parents; loops; centerlines (scaled)",
            per_sample=True,
            pools=lambda p: p["length_mm"] == 0,  # the cohort mean
        ),
        declared_stage(
            "vessels",
            "05_vessels.py",
            ("parent", "scale"),
            "data: head vessels (sample, branch, point): centerline points and radii from the "
            "ostium outward, length, takeoff; in the scaled frame",
            per_sample=True,
        ),
        declared_stage(
            "gsdf",
            "06_gsdf.py",
            ("scale",),
            "data: scaled parents with gdf, membership and gsdf",
            per_sample=True,
        ),
        declared_stage(
            "remesh",
            "07_remesh.py",
            ("gsdf",),
            "data: shape(sample, vertex, feature) on the common (xi, eta) grid",
        ),
        declared_stage(
            "align",
            "08_align.py",
            ("remesh", "vessels"),
            "data: the remeshed cohort after GPA (rotation, translation); vessels: the head "
            "vessels moved with their parents",
        ),
        # cohort: the synthetic ground truth, against which the modes are compared
        declared_stage(
            "pca",
            "09_pca.py",
            ("align", "cohort"),
            "data: the shape model (parent grid, then head vessels); evaluation: compactness, "
            "generalization, specificity; blocks: the same per block",
        ),
        declared_stage(
            "metrics",
            "10_metrics.py",
            ("cohort", "parent", "scale", "vessels", "pca"),
            "data: morphometrics (sample, metric) in each sample's own mm; correlation: each "
            "metric against the first modes' scores",
        ),
        declared_stage(
            "reconstruct",
            "11_reconstruct.py",
            ("pca", "align", "cohort", "scale"),
            "data: errors with n modes, some shapes; whole: the whole-aorta surfaces against "
            "their inputs",
        ),
        declared_stage(
            "generate",
            "12_generate.py",
            ("pca",),
            "data: generated shapes (their VTP files under shapes/)",
        ),
        declared_stage(
            "figures",
            "13_figures.py",
            (
                "cohort",
                "parent",
                "parameterize",
                "branches",
                "scale",
                "gsdf",
                "remesh",
                "align",
                "pca",
                "metrics",
                "reconstruct",
            ),
            "figures/: the thesis figures (PNG, HTML) and index.html",
            publish=("figures",),
            draws=True,
        ),
        declared_stage(
            "explorer",
            "14_explorer.py",
            ("pca", "reconstruct", "align"),
            "explorer.html: the PC explorer as one HTML file",
            publish=("explorer.html",),
            draws=True,
        ),
        declared_stage(
            "cases",
            "15_cases.py",
            ("pca",),
            "data: CFD cases drawn from the model (their folders under cases/: surface.vtp, "
            "one STL per face, mesh.vtu, case.json); rejected draws and reasons in attrs",
        ),
    ]
}
assert all(n in STAGE_NAMES for n in STAGES), "stage names must come from STAGE_NAMES"
