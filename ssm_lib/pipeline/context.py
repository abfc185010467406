"""What a stage notebook uses to talk to the pipeline: its inputs by stage name, its output."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

STATUS_FILE = "_status.json"  # samples and failures, handed from the notebook to the runner


def find_registry(start: str | os.PathLike | None = None) -> Path:
    """The registry a notebook run by hand uses: ``$SSM_REGISTRY``, else the ``registry/``
    folder of the working folder or of its nearest parent that has one (a notebook opened from
    ``notebooks/`` finds the project's registry), else ``./registry``."""
    if os.environ.get("SSM_REGISTRY"):
        return Path(os.environ["SSM_REGISTRY"])
    here = Path(start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        if (folder / "registry").is_dir():
            return folder / "registry"
    return here / "registry"


class UndeclaredInputError(RuntimeError):
    """A notebook opened the entry of a stage that is not among its declared inputs: that read
    would be in neither the entry's id nor its lineage."""


class StageContext:
    """A notebook's view of its run. The constructor only stores what papermill injected.

    ``load(stage)`` opens an input entry's dataset by stage name (the id this run gave it, or
    ``latest`` when the notebook runs on its own); ``write(...)`` writes the entry's datasets
    into the folder ``ssm run`` prepared (or, run by hand, a scratch folder under ``reports/``,
    which is never registered). A stage notebook makes it with :meth:`from_notebook`, which
    also gives it the stage's own parameters (``parameters``) and declared inputs (``inputs``).

    Only declared inputs can be opened: the stages in ``inputs`` when they are known, else,
    under ``ssm run`` (``output_dir`` or ``input_ids`` given), the stages of ``input_ids``.
    """

    def __init__(
        self,
        stage: str,
        registry_dir: str = "",
        output_dir: str = "",
        input_ids: str = "{}",
        *,
        parameters: Mapping[str, Any] | None = None,
        inputs: Sequence[str] | None = None,
        workers: int = 2,
        scheduler: str = "",
        max_failures: int = -1,
    ):
        self.stage = stage
        self.registry_dir = registry_dir
        self.output_dir = output_dir
        self.input_ids = json.loads(input_ids) if isinstance(input_ids, str) else dict(input_ids)
        self.parameters = dict(parameters or {})
        self.inputs = tuple(inputs) if inputs is not None else None
        self.workers = workers
        self.scheduler = scheduler
        self.max_failures = max_failures
        self._views: Path | None = None

    @classmethod
    def from_notebook(cls, stage: str, namespace: Mapping[str, Any]) -> StageContext:
        """The context of ``stage``'s notebook from the variables of its parameters cell
        (``globals()``, after papermill's injected cell): the run settings, and as
        ``parameters`` the stage's own parameters (the names the stage table read from that
        cell), which is what the notebook records in its datasets."""
        from ssm_lib.pipeline.stages import RUN_SETTINGS, STAGES

        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; stages: {', '.join(STAGES)}")
        spec = STAGES[stage]
        missing = [n for n in (*spec.parameters, *RUN_SETTINGS) if n not in namespace]
        if missing:
            raise NameError(
                f"stage {stage}: the notebook defines no {', '.join(missing)}; "
                f"StageContext.from_notebook({stage!r}, globals()) must come after "
                "the parameters cell"
            )
        return cls(
            stage,
            namespace["registry_dir"],
            namespace["output_dir"],
            namespace["input_ids"],
            parameters={n: namespace[n] for n in spec.parameters},
            inputs=spec.inputs,
            workers=int(namespace["workers"]),
            scheduler=namespace["scheduler"],
            max_failures=int(namespace["max_failures"]),
        )

    @property
    def parallel(self) -> dict[str, Any]:
        """The per-sample settings of this run as keyword arguments of
        :func:`ssm_lib.pipeline.parallel.map_samples`: workers, scheduler, max_failures."""
        return {
            "workers": self.workers,
            "scheduler": self.scheduler or None,
            "max_failures": None if self.max_failures < 0 else self.max_failures,
        }

    def map_samples(self, func, items: Mapping[str, Any], **kw):
        """:func:`ssm_lib.pipeline.parallel.map_samples` with this run's settings and the
        stage's name on its progress bar and errors: ``({sample: result}, {sample: error})``."""
        from ssm_lib.pipeline.parallel import map_samples

        return map_samples(
            func, dict(items), **{"desc": self.stage, "stage": self.stage, **self.parallel, **kw}
        )

    @property
    def registry(self):
        from ssm_lib.pipeline.registry import Registry

        return Registry(self.registry_dir or find_registry())

    def _declared(self) -> Sequence[str] | None:
        """The stages this notebook may read (``None``: any, a notebook run by hand with no
        declaration)."""
        if self.inputs is not None:
            return self.inputs
        if self.output_dir or self.input_ids:
            return tuple(self.input_ids)
        return None

    def entry(self, stage: str):
        """This run's entry of the input ``stage`` (the id ``ssm run`` gave, else ``latest``).
        A stage that is not a declared input is an :class:`UndeclaredInputError`: what a
        notebook reads must be in its entry's id and lineage."""
        declared = self._declared()
        if declared is not None and stage not in declared:
            raise UndeclaredInputError(
                f"stage {self.stage} read {stage}, which is not a declared input: add it to the "
                f"stage table (the inputs of {self.stage} in ssm_lib/pipeline/stages.py)"
            )
        return self.registry.entry(stage, self.input_ids.get(stage, "latest"))

    def load(self, stage: str, name: str = "data"):
        """The dataset ``name`` of this run's ``stage`` entry, loaded into memory."""
        return self.entry(stage).open_dataset(name)

    @property
    def out(self) -> Path:
        path = (
            Path(self.output_dir)
            if self.output_dir
            else self.registry.root.parent / "reports" / "scratch" / self.stage
        )
        path.mkdir(parents=True, exist_ok=True)
        return path

    @property
    def views(self) -> Path:
        """A folder for the pictures the notebook shows beside its data (quick looks): not part
        of the entry (the stages that draw, ``figures`` and ``explorer``, make the pictures
        that are kept), removed when the notebook's process ends."""
        if self._views is None:
            import atexit
            import shutil
            import tempfile

            self._views = Path(tempfile.mkdtemp(prefix=f"ssm-{self.stage}-views-"))
            atexit.register(shutil.rmtree, self._views, ignore_errors=True)
        return self._views

    def write(self, datasets: dict, samples: list[str], failed: dict[str, str]) -> Path:
        """Write ``{name: Dataset}`` as ``<name>.nc`` (netCDF4) and the sample record."""
        for name, ds in datasets.items():
            # zlib on numeric variables: a 24-aorta cohort goes from 47 MB to about half.
            enc = {
                v: {"zlib": True, "complevel": 4}
                for v in ds.variables
                if ds[v].dtype.kind in "biuf"
            }
            ds.to_netcdf(self.out / f"{name}.nc", engine="netcdf4", encoding=enc)
        (self.out / STATUS_FILE).write_text(
            json.dumps({"samples": list(samples), "failed": dict(failed)}, sort_keys=True, indent=1)
        )
        if not self.output_dir:
            print(
                f"run by hand: wrote {sorted(datasets)} to {self.out} (not registered; "
                "`ssm run` registers entries)"
            )
        return self.out
