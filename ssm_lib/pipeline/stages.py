"""The pipeline's stage table: one place that declares every stage's notebook, inputs,
parameters (with defaults) and output. The runner (:mod:`ssm_lib.pipeline.runner`) reads only this."""

from __future__ import annotations

import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ssm_lib.pipeline.steps import (
    align,
    branches,
    cohort,
    generate,
    gsdf,
    parameterize,
    parent,
    pca,
    reconstruct,
    remesh,
    scale,
)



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
STAGE_NAMES = ("cohort", "parent", "parameterize", "branches", "scale", "gsdf", "remesh",
               "align", "pca", "reconstruct", "generate", "figures", "explorer")

#: parameters every notebook takes from the runner; they are not part of an entry's identity.
#: (Help comments in a parameters cell must not contain "=": papermill cannot parse them.)
RUN_SETTINGS = {
    "registry_dir": "",    # the registry folder (empty: $SSM_REGISTRY or ./registry)
    "output_dir": "",      # the temporary folder of the entry, set by `ssm run` (empty: scratch)
    "input_ids": "{}",     # JSON {input stage: entry id}, set by `ssm run` ({}: latest)
    "workers": 2,          # local dask workers for per-sample work (0: in this process)
    "scheduler": "",       # address of an existing dask scheduler (empty: a local cluster)
    "max_failures": -1,    # stop when more samples fail (-1: no limit)
}


@dataclass(frozen=True)
class Stage:
    """One stage: its notebook (in ``notebooks/``), the stages it reads, its parameters with
    defaults, what it writes, and an optional fingerprint of external inputs (a cohort folder's
    content hash) that enters the entry id beside the parameters."""

    name: str
    notebook: str
    inputs: tuple[str, ...]
    parameters: dict
    output: str
    fingerprint: Callable[[dict], dict] | None = field(default=None, compare=False)
    publish: tuple[str, ...] = ()  # files or folders of the entry that `ssm run` copies to reports/

    @property
    def path(self) -> Path:
        p = Path(self.notebook)
        return p if p.is_absolute() else NOTEBOOKS / p


STAGES: dict[str, Stage] = {
    s.name: s
    for s in [
        Stage("cohort", "00_cohort.ipynb", (), dict(cohort.PARAMETERS),
              "data: opened meshes (ragged); ends: vessel ends; truth: synthetic ground truth",
              fingerprint=lambda p: cohort.source_fingerprint(p["source"])),
        Stage("parent", "01_parent.ipynb", ("cohort",), dict(parent.PARAMETERS),
              "data: filled parents; holes: parents with holes; loops: ostium loops; "
              "centerlines: parent centerlines"),
        Stage("parameterize", "02_parameterize.ipynb", ("parent",), dict(parameterize.PARAMETERS),
              "data: filled parents with xi, eta and the folded-triangle counts"),
        Stage("branches", "03_branches.ipynb", ("parent", "parameterize"),
              dict(branches.PARAMETERS), "loops: ostium loops on the filled parent with xi, eta"),
        Stage("scale", "04_scale.ipynb", ("parent", "parameterize", "branches"),
              dict(scale.PARAMETERS), "data: scaled parents; loops; centerlines (scaled)"),
        Stage("gsdf", "05_gsdf.ipynb", ("scale",), dict(gsdf.PARAMETERS),
              "data: scaled parents with gdf, membership and gsdf"),
        Stage("remesh", "06_remesh.ipynb", ("gsdf",), dict(remesh.PARAMETERS),
              "data: shape(sample, vertex, feature) on the common (xi, eta) grid"),
        Stage("align", "07_align.ipynb", ("remesh",), dict(align.PARAMETERS),
              "data: the remeshed cohort after GPA (rotation, translation)"),
        Stage("pca", "08_pca.ipynb", ("align",), dict(pca.PARAMETERS),
              "data: the shape model; evaluation: compactness, generalization, specificity"),
        Stage("reconstruct", "09_reconstruct.ipynb", ("pca", "align"),
              dict(reconstruct.PARAMETERS), "data: errors with n modes, some shapes"),
        Stage("generate", "10_generate.ipynb", ("pca",), dict(generate.PARAMETERS),
              "data: generated shapes (their VTP files under shapes/)", publish=()),
        Stage("figures", "11_figures.ipynb", ("parameterize", "branches", "scale", "gsdf",
                                              "remesh", "align", "pca", "reconstruct"), {},
              "figures/: the thesis figures (PNG, HTML) and index.html", publish=("figures",)),
        Stage("explorer", "12_explorer.ipynb", ("pca", "reconstruct", "align"), {"n_modes": 5},
              "explorer.html: the PC explorer as one HTML file", publish=("explorer.html",)),
    ]
}
assert all(n in STAGE_NAMES for n in STAGES), "stage names must come from STAGE_NAMES"
