"""What a stage notebook uses to talk to the pipeline: its inputs by stage name, its output."""

from __future__ import annotations

import json
import os
from pathlib import Path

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


class StageContext:
    """A notebook's view of its run. The constructor only stores what papermill injected.

    ``load(stage)`` opens an input entry's dataset by stage name (the id this run gave it, or
    ``latest`` when the notebook runs on its own); ``write(...)`` writes the entry's datasets
    into the folder ``ssm run`` prepared (or, run by hand, a scratch folder under ``reports/``,
    which is never registered).
    """

    def __init__(self, stage: str, registry_dir: str = "", output_dir: str = "",
                 input_ids: str = "{}"):
        self.stage = stage
        self.registry_dir = registry_dir
        self.output_dir = output_dir
        self.input_ids = json.loads(input_ids) if isinstance(input_ids, str) else dict(input_ids)

    @property
    def registry(self):
        from ssm_lib.pipeline.registry import Registry

        return Registry(self.registry_dir or find_registry())

    def entry(self, stage: str):
        return self.registry.entry(stage, self.input_ids.get(stage, "latest"))

    def load(self, stage: str, name: str = "data"):
        """The dataset ``name`` of this run's ``stage`` entry, loaded into memory."""
        return self.entry(stage).open_dataset(name)

    @property
    def out(self) -> Path:
        path = (Path(self.output_dir) if self.output_dir
                else self.registry.root.parent / "reports" / "scratch" / self.stage)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def write(self, datasets: dict, samples: list[str], failed: dict[str, str]) -> Path:
        """Write ``{name: Dataset}`` as ``<name>.nc`` (netCDF4) and the sample record."""
        for name, ds in datasets.items():
            # zlib on numeric variables: a 24-aorta cohort goes from 47 MB to about half.
            enc = {v: {"zlib": True, "complevel": 4} for v in ds.variables
                   if ds[v].dtype.kind in "biuf"}
            ds.to_netcdf(self.out / f"{name}.nc", engine="netcdf4", encoding=enc)
        (self.out / STATUS_FILE).write_text(json.dumps(
            {"samples": list(samples), "failed": dict(failed)}, sort_keys=True, indent=1))
        if not self.output_dir:
            print(f"run by hand: wrote {sorted(datasets)} to {self.out} (not registered; "
                  "`ssm run` registers entries)")
        return self.out
