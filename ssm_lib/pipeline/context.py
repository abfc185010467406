"""What a stage notebook uses to talk to the pipeline: its inputs by stage name, its output."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

STATUS_FILE = "_status.json"  # samples and failures, handed from the notebook to the runner
PLAN_FILE = "_plan.json"  # the stage's sample-key salt, handed from the runner to the notebook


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
        self.reused = 0  # samples whose parts this run reuses (set by to_run)
        self._digests: dict[str, str] = {}  # sample -> sha256 of the part computed now
        self._checked: dict[str, str] = {}  # sample -> key of the stored part to_run checked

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

        # with samples reused from the store, every computed one failing leaves a cohort
        kw.setdefault("require_one", not self.reused)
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

    def load(self, stage: str, name: str = "data", samples=None):
        """The dataset ``name`` of this run's ``stage`` entry, loaded into memory (for a
        per-sample stage, only ``samples`` when given)."""
        return self.entry(stage).open_dataset(name, samples=samples)

    def open(self, stage: str, name: str = "data"):
        """The dataset ``name`` of this run's ``stage`` entry opened lazily
        (:meth:`~ssm_lib.pipeline.registry.Entry.open_lazy`): a stage that goes through a
        cohort one sample at a time never holds it whole. Close it when done."""
        return self.entry(stage).open_lazy(name)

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

    # ---- per-sample stages (ssm_lib.pipeline.parts)
    @property
    def key_parameters(self) -> dict[str, Any]:
        """The parameters a sample's part depends on (and records): the stage's own, without
        those its sample key leaves out (``Stage.key_ignores``: stage 00's source folder,
        cohort size and seed, which the sample's own input hash covers)."""
        from ssm_lib.pipeline.stages import STAGES

        ignored = STAGES[self.stage].key_ignores if self.stage in STAGES else ()
        return {k: v for k, v in self.parameters.items() if k not in ignored}

    @property
    def salt(self) -> str:
        """This stage's share of its sample keys: handed over by ``ssm run``, or computed from
        the stage's parameters and code when the notebook runs by hand."""
        plan = Path(self.output_dir) / PLAN_FILE if self.output_dir else None
        if plan is not None and plan.is_file():
            return json.loads(plan.read_text())["sample_salt"]
        from ssm_lib.pipeline.hashing import stage_code
        from ssm_lib.pipeline.stages import STAGES

        spec = STAGES[self.stage]
        return spec.salt(self.parameters, stage_code(spec.path, draws=spec.draws).hash)

    def sample_keys(
        self, sources: Mapping[str, str] | None = None, cohort: Mapping[str, str] | None = None
    ) -> dict[str, str]:
        """{sample: part key} for this run, in sample order. Stage 00 gives ``sources``
        ({sample: hash of its input}); the others key each sample on its keys in every input
        stage, over the samples all inputs have (in the first input's order). ``cohort``: what
        the stage took from the whole cohort this time (a pooled value), in every key."""
        from ssm_lib.pipeline.parts import stage_keys

        if sources is not None:
            return stage_keys(self.salt, {}, sources, cohort)
        by_input = {
            i: self.entry(i).part_keys()
            for i in (self.inputs if self.inputs is not None else self.input_ids)
        }
        by_input = {i: k for i, k in by_input.items() if k}  # inputs that are per-sample
        return stage_keys(self.salt, by_input, extra=cohort)

    def to_run(self, keys: Mapping[str, str]) -> list[str]:
        """The samples of ``keys`` with no whole part in the store: the ones to compute. A
        corrupt part is never reused: its sample is computed again."""
        from ssm_lib.pipeline.parts import PartStore

        store = PartStore(self.registry.root)
        todo = [s for s, k in keys.items() if not store.valid(self.stage, k)]
        self._checked = {s: keys[s] for s in keys if s not in todo}  # write_index trusts these
        self.reused = len(keys) - len(todo)
        return todo

    def run_samples(
        self, task, args: Mapping[str, Any], keys: Mapping[str, str], **kw
    ) -> tuple[dict[str, Any], dict[str, str]]:
        """Compute the samples of ``args`` ({sample: argument}, the ones :meth:`to_run` gave)
        on the workers: each reads its own input parts from the registry, runs
        ``task(sample, inputs, argument)`` and stores its part (:func:`ssm_lib.pipeline.parts.
        run_part`); only each sample's small summary comes back. Returns ({sample: summary},
        {sample: error})."""
        from ssm_lib.pipeline.parts import run_part

        root = str(self.registry.root)
        parts = self._input_parts(args)
        jobs = {s: (root, self.stage, s, keys[s], parts[s], task, a) for s, a in args.items()}
        results, failed = self.map_samples(run_part, jobs, **kw)
        self._digests.update({s: d for s, (d, _) in results.items()})
        return {s: summary for s, (_, summary) in results.items()}, failed

    def _input_parts(self, samples) -> dict[str, dict[str, tuple[str, str]]]:
        """{sample: {input stage: (its part key, sha256 of its part.json)}} from the input
        entries' indexes (the stages that store parts)."""
        indexes = {
            i: self.entry(i).part_index().get("parts", {})
            for i in (self.inputs if self.inputs is not None else self.input_ids)
        }
        return {
            s: {i: (idx[s]["key"], idx[s]["sha256"]) for i, idx in indexes.items() if s in idx}
            for s in samples
        }

    def input_samples(self, stage: str) -> list[str]:
        """The samples of input ``stage``'s entry, in its order."""
        return list(self.entry(stage).samples)

    def map_parts(self, task, args: Mapping[str, Any], **kw):
        """For a cohort stage: ``task(sample, inputs, argument)`` for each sample of ``args``
        on the workers, each reading its own input parts from the registry (nothing is stored
        per sample, and the kernel never holds the inputs). Returns ({sample: result},
        {sample: error}) as :meth:`map_samples`."""
        from ssm_lib.pipeline.parts import run_on_inputs

        root = str(self.registry.root)
        parts = self._input_parts(args)
        jobs = {s: (root, s, parts[s], task, a) for s, a in args.items()}
        return self.map_samples(run_on_inputs, jobs, **kw)

    def own(self, name: str, samples, keys: Mapping[str, str]):
        """Dataset ``name`` of this stage's parts for ``samples`` (for the quick looks), or
        None when there is none."""
        from ssm_lib.pipeline.parts import PartStore, assemble

        store = PartStore(self.registry.root)
        parts = {
            s: {"key": keys[s], "sha256": store.meta_digest(self.stage, keys[s])}
            for s in samples
            if store.record(self.stage, keys[s]) is not None
        }
        return assemble(store, self.stage, {"parts": parts}, name) if parts else None

    def write_index(self, keys: Mapping[str, str], failed: Mapping[str, str]) -> None:
        """Write the entry's index of every sample's part, computed now or before, in the
        order of ``keys``; the samples of ``failed`` (and those with no part) are left out."""
        from ssm_lib.pipeline.parts import PARTS_FILE, PartStore

        store = PartStore(self.registry.root)
        parts, names = {}, set()
        for s, k in keys.items():
            if s in failed:
                continue
            rec = store.record(self.stage, k)
            checked = s in self._digests or self._checked.get(s) == k
            if rec is None or not (checked or store.valid(self.stage, k)):
                continue  # neither computed now nor stored before
            parts[s] = {
                "key": k,
                "sha256": self._digests.get(s) or store.meta_digest(self.stage, k),
            }
            names |= {f[:-3] for f in rec.get("files", {})}
        (self.out / PARTS_FILE).write_text(
            json.dumps({"datasets": sorted(names), "parts": parts}, indent=1) + "\n"
        )
        computed = [s for s in keys if s in self._digests or s in failed]
        self._status(list(parts), failed, computed)
        print(
            f"{len(parts)} samples in the entry: {len(self._digests)} computed now, "
            f"{len(parts) - len(self._digests)} reused; {len(failed)} failed"
        )

    def write(self, datasets: dict, samples: list[str], failed: dict[str, str]) -> Path:
        """Write ``{name: Dataset}`` as ``<name>.nc`` (netCDF4) and the sample record."""
        import dask

        from ssm_lib.pipeline.parts import write_netcdf

        # A variable computed lazily (a dask array, e.g. stage 08's aligned cohort, read from
        # its input one sample at a time) is computed and written chunk by chunk, here, in
        # this thread: never on a cluster, which cannot see the files it reads.
        with dask.config.set(scheduler="synchronous"):
            for name, ds in datasets.items():
                write_netcdf(ds, self.out / f"{name}.nc")
        return self._status(samples, failed, None)

    def _status(self, samples, failed, computed) -> Path:
        record = {"samples": list(samples), "failed": dict(failed)}
        if computed is not None:
            record["computed"] = list(computed)
        (self.out / STATUS_FILE).write_text(json.dumps(record, sort_keys=True, indent=1))
        if not self.output_dir:
            print(
                f"run by hand: wrote {len(samples)} samples to {self.out} (not registered; "
                "`ssm run` registers entries)"
            )
        return self.out
