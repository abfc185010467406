"""The runner: executes the stage notebooks in order with papermill, each into its registry entry.

A stage's entry id is the hash of {stage, parameters (with the fingerprint of external inputs),
input entry ids, code hash}. When that entry exists the stage is fresh and does not run; a changed
parameter therefore re-runs that stage and, through the changed input id, every stage after it.
"""

from __future__ import annotations

import json
import shutil
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from ssm_lib.pipeline.context import PLAN_FILE, STATUS_FILE
from ssm_lib.pipeline.hashing import ImportGraph, StageCode, changes, entry_id, stage_code
from ssm_lib.pipeline.notebooks import load_notebook
from ssm_lib.pipeline.registry import CorruptEntryError, Registry, RegistryError
from ssm_lib.pipeline.stages import RUN_SETTINGS, STAGE_NAMES, STAGES, Stage

#: exceptions raised in a notebook whose message already says what failed and what to do
USER_ERRORS = {
    "SampleError",
    "NoSampleLeft",
    "TooManyFailures",
    "RegistryError",
    "CorruptEntryError",
    "PipelineError",
    "UndeclaredInputError",
}


class PipelineError(RuntimeError):
    """A stage failed or was asked for wrongly; the message says which and what to do."""


def _coerce(stage: str, name: str, value, default):
    """A parameter value given as text (``-p``) or YAML, converted to the default's type."""
    kind = type(default)
    if isinstance(value, kind) and not (kind is int and isinstance(value, bool)):
        return value
    if isinstance(value, str):
        text = value.strip()
        try:
            if kind is bool:
                if text.lower() in ("true", "1", "yes"):
                    return True
                if text.lower() in ("false", "0", "no"):
                    return False
                raise ValueError
            if kind is int:
                return int(text)
            if kind is float:
                return float(text)
            return text
        except ValueError:
            pass
    elif kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    elif kind is str and isinstance(value, (int, float)):
        return str(value)
    raise PipelineError(
        f"parameter {stage}.{name}={value!r}: expected {kind.__name__} (default {default!r})"
    )


def resolve_parameters(
    overrides: dict[str, dict] | None = None, stages: dict[str, Stage] = STAGES
) -> dict[str, dict]:
    """Each stage's parameters: its defaults with ``overrides`` ({stage: {name: value}}) applied.
    An unknown stage or parameter is an error (a typo must not pass silently)."""
    out = {name: dict(s.parameters) for name, s in stages.items()}
    for stage, values in (overrides or {}).items():
        if stage not in stages:
            known = ", ".join(stages)
            hint = " (not built yet)" if stage in STAGE_NAMES else ""
            raise PipelineError(f"unknown stage {stage!r}{hint} in the parameters; stages: {known}")
        for name, value in (values or {}).items():
            if name not in stages[stage].parameters:
                raise PipelineError(
                    f"unknown parameter {stage}.{name}; {stage} takes "
                    f"{', '.join(sorted(stages[stage].parameters))}"
                )
            out[stage][name] = _coerce(stage, name, value, stages[stage].parameters[name])
    return out


def parse_overrides(pairs: list[str], params_file: str | Path | None = None) -> dict[str, dict]:
    """``--params FILE.yaml`` ({stage: {name: value}}) then ``-p stage.name=value`` pairs."""
    out: dict[str, dict] = {}
    if params_file:
        import yaml

        try:
            data = yaml.safe_load(Path(params_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise PipelineError(f"cannot read parameters file {params_file}: {exc}") from exc
        if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
            raise PipelineError(f"{params_file}: expected a mapping {{stage: {{name: value}}}}")
        for stage, values in data.items():
            out.setdefault(str(stage), {}).update(values)
    for pair in pairs:
        key, sep, value = pair.partition("=")
        stage, dot, name = key.partition(".")
        if not sep or not dot or not stage or not name:
            raise PipelineError(f"-p {pair!r}: write stage.name=value, e.g. -p cohort.seed=3")
        out.setdefault(stage, {})[name] = value
    return out


@dataclass
class Planned:
    """A stage as this run would execute it."""

    stage: Stage
    id: str
    parameters: dict  # the entry's parameters: the stage's own plus the input fingerprint
    run_parameters: dict  # what the notebook receives (without the fingerprint)
    inputs: dict[str, str]
    code_hash: str
    code: StageCode  # what code_hash covers: the notebook, the modules, the packages


def plan(
    params: dict[str, dict],
    until: str | None = None,
    stages: dict[str, Stage] = STAGES,
    package_dir: Path | None = None,
) -> list[Planned]:
    """The stages up to ``until`` with the ids their entries will have. A stage's code hash
    covers its notebook, the modules of ``package_dir`` (default: this ``ssm_lib``) the notebook
    imports and the versions of the distributions they import
    (:func:`ssm_lib.pipeline.hashing.stage_code`)."""
    names = list(stages)
    if until is not None:
        if until not in stages:
            hint = " (not built yet)" if until in STAGE_NAMES else ""
            raise PipelineError(f"--until {until!r}{hint}: stages are {', '.join(names)}")
        names = names[: names.index(until) + 1]
    ids: dict[str, str] = {}
    out = []
    graph = ImportGraph(package_dir)
    for name in names:
        s = stages[name]
        missing = [i for i in s.inputs if i not in ids]
        if missing:
            raise PipelineError(f"stage {name} reads {missing}, which come after it in the table")
        p = dict(params[name])
        entry_params = dict(p, **(s.fingerprint(p) if s.fingerprint else {}))
        inputs = {i: ids[i] for i in s.inputs}
        code = stage_code(s.path, graph=graph, draws=s.draws)
        eid = entry_id(name, entry_params, inputs, code.hash)
        ids[name] = eid
        out.append(Planned(s, eid, entry_params, p, inputs, code.hash, code))
    return out


def canonical_notebook(path: Path, replace: dict[str, str] | None = None) -> None:
    """Make an executed notebook reproducible byte for byte: drop papermill's and Jupyter's
    timings and the progress bars (stderr streams, whose rates vary), give the injected cell a
    fixed id, and write run-specific paths through ``replace`` ({text: placeholder}); keep code,
    results and papermill's record of the parameters and of any exception."""
    import nbformat

    def sub(text: str) -> str:
        for old, new in (replace or {}).items():
            text = text.replace(old, new)
        return text

    nb = nbformat.read(path, as_version=4)
    pm_meta = nb.metadata.get("papermill", {})
    for key in ("start_time", "end_time", "duration", "input_path", "output_path"):
        pm_meta.pop(key, None)
    pm_meta["parameters"] = {
        k: sub(v) if isinstance(v, str) else v for k, v in pm_meta.get("parameters", {}).items()
    }
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        for key in ("start_time", "end_time", "duration"):
            cell.metadata.get("papermill", {}).pop(key, None)
        if "injected-parameters" in cell.metadata.get("tags", []):
            cell.id = "injected-parameters"
            cell.source = sub(cell.source)
        if cell.cell_type == "code":
            cell.outputs = [
                o
                for o in cell.outputs
                if not (o.get("output_type") == "stream" and o.get("name") == "stderr")
            ]
    nbformat.write(nb, path)


def _export_html(notebook: Path, target: Path) -> None:
    from nbconvert import HTMLExporter

    body, _ = HTMLExporter().from_filename(str(notebook))
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(body, encoding="utf-8")


def run(
    params: dict[str, dict],
    *,
    registry: Registry,
    until: str | None = None,
    workers: int = 2,
    scheduler: str = "",
    max_failures: int = -1,
    reports: Path | None = Path("reports"),
    stages: dict[str, Stage] = STAGES,
    log=print,
    progress: bool = True,
    verbose: bool = False,
    parallel_stages: int = 2,
) -> list[tuple[str, str, str]]:
    """Run the pipeline; returns (stage, id, "ran" | "fresh") per stage, in the stage table's
    order. A stage whose entry exists is not run; ``<stage>/latest`` points at this run's entry
    afterwards. Each sample a stage refused is logged in one line with its reason. ``verbose``
    shows all the kernels and dask print, library warnings included
    (:mod:`ssm_lib.pipeline.console`). With ``workers`` and no ``scheduler``, one local dask
    cluster serves every stage of the run.

    Up to ``parallel_stages`` stages whose inputs are all made run at the same time (1: one
    after the other), started in the table's order; their tasks share the run's dask workers.
    Only the first of them to start shows its progress bars. After a stage fails no other
    starts, those running end, and the failure is raised."""
    if parallel_stages < 1:
        raise PipelineError(
            f"--parallel-stages {parallel_stages}: give at least 1 (1 runs the stages one after "
            "the other)"
        )
    with ExitStack() as cluster:
        return _Run(
            registry, workers, scheduler, max_failures, reports, log, progress, verbose, cluster
        ).all(plan(params, until, stages), parallel_stages)


class _Run:
    """One ``ssm run``: the stages it starts, each in a thread of its own, and what they share
    (the registry, the dask cluster, the console)."""

    def __init__(
        self, registry, workers, scheduler, max_failures, reports, log, progress, verbose,
        cluster: ExitStack,
    ):  # fmt: skip
        from ssm_lib.pipeline.kernel import _Stream

        self.registry, self.workers, self.scheduler = registry, workers, scheduler
        self.max_failures, self.reports = max_failures, reports
        self.verbose, self.cluster = verbose, cluster
        self.writable = registry.writable()
        self.local = ""  # the address of the run's one LocalCluster, started when first needed
        self.bars = _Stream(sys.stderr) if progress else None
        self.bars_owner: str | None = None  # the stage whose progress bars stream now
        self._log, self._lock = log, threading.Lock()
        self.runs: dict[str, object] = {}  # stage -> its NotebookRun, while it runs
        self.spare = None  # a kernel started ahead for the next stage (kernel.SpareKernel)
        self.to_start = 0  # stages of the run not started yet
        self.stopping = False  # Ctrl-C came: a stage starting now stops at once

    def log(self, line: str) -> None:
        with self._lock:
            if self.bars is not None:
                self.bars.end_line()  # not in the middle of another stage's progress bar
            self._log(line)

    def all(self, planned: list[Planned], parallel: int) -> list[tuple[str, str, str]]:
        state: dict[str, tuple[str, str, str]] = {}  # stage -> (stage, id, "ran" | "fresh")
        pending = list(planned)
        threads: dict[str, threading.Thread] = {}
        outcome: dict[str, BaseException] = {}
        changed = threading.Event()  # a stage thread ended
        error: BaseException | None = None

        def work(p: Planned) -> None:
            try:
                state[p.stage.name] = self.stage(p)
            except BaseException as exc:  # noqa: BLE001 -- handed to the main thread
                outcome[p.stage.name] = exc
            finally:
                changed.set()

        try:
            while pending or threads:
                for p in list(pending):
                    if error is not None or len(threads) >= parallel:
                        break
                    if not all(i in state for i in p.stage.inputs):
                        continue  # an input is still being made
                    pending.remove(p)
                    self.to_start = len(pending)
                    try:
                        if self.fresh(p):
                            state[p.stage.name] = (p.stage.name, p.id, "fresh")
                            continue
                        self.prepare(p)
                    except (PipelineError, RegistryError) as exc:
                        error = exc
                        break
                    t = threading.Thread(target=work, args=(p,), name=f"stage-{p.stage.name}")
                    threads[p.stage.name] = t
                    t.start()
                if error is not None and not threads:
                    break
                if not threads:
                    if pending:  # plan() has put every stage after the stages it reads
                        names = ", ".join(p.stage.name for p in pending)
                        raise PipelineError(f"stages {names} read stages this run does not make")
                    break
                # an Event, not Thread.join: see ssm_lib.pipeline.kernel.execute_notebook
                changed.wait(0.2)
                changed.clear()
                if error is None and outcome:  # failed, though its thread may not have ended
                    error = next(iter(outcome.values()))
                for name in [n for n, t in threads.items() if not t.is_alive()]:
                    del threads[name]
        except KeyboardInterrupt:
            self.stop(threads, changed)
        if error is not None:
            raise error
        done = [state[p.stage.name] for p in planned]
        if done and all(s == "fresh" for _, _, s in done):
            self.log("nothing changed: no stage ran")
        return done

    def stop(self, threads: dict[str, threading.Thread], changed: threading.Event) -> None:
        """Ctrl-C: stop every running stage (``ssm_lib.pipeline.kernel.stop_runs``) and raise
        StageInterrupted naming them; their entries are not written."""
        from ssm_lib.pipeline.kernel import StageInterrupted, stop_runs

        self.stopping = True
        names = list(threads)
        all_done = threading.Event()

        def watch() -> None:
            for t in list(threads.values()):
                t.join()
            all_done.set()

        threading.Thread(target=watch, daemon=True).start()
        stop_runs([self.runs[n] for n in names if n in self.runs], all_done)
        all_done.wait(10.0)
        if self.bars is not None:
            self.bars.end_line()
        which = (
            f"stage {names[0]}: its entry was"
            if len(names) == 1
            else f"stages {', '.join(names)}: their entries were"
        )
        raise StageInterrupted(f"during {which} not written") from None

    def fresh(self, p: Planned) -> bool:
        """Whether ``p``'s entry exists (checked whole, then reused); logged."""
        name, registry = p.stage.name, self.registry
        if not registry.exists(name, p.id):
            return False
        try:  # reused only when whole: a changed byte must not spread downstream
            entry = registry.checked_entry(name, p.id)
        except CorruptEntryError as exc:
            raise PipelineError(str(exc)) from None
        if self.writable:
            registry.set_ref(name, "latest", p.id)
        if self.reports is not None:
            _publish(entry.path, self.reports, p.stage.publish)
        self.log(f"{name}: fresh ({p.id}), not run")
        for line in refusal_lines(name, entry.failed):
            self.log(line)
        return True

    def prepare(self, p: Planned) -> None:
        """What must hold before ``p`` runs (raises PipelineError), and the run's cluster."""
        import papermill as pm

        name, registry = p.stage.name, self.registry
        if registry.incomplete(name, p.id):
            raise PipelineError(
                f"[{name}] entry {p.id} is corrupt (its folder {registry.entry_path(name, p.id)} "
                "has no meta.json): delete it or run ssm registry verify --repair"
            )
        if not self.writable:
            raise PipelineError(
                f"[{name}] the registry {registry.root} is read-only: stage "
                f"{name} must run ({p.id} is not in it) and cannot be written; "
                "use a writable registry (--registry DIR)"
            )
        declared = set(pm.inspect_notebook(load_notebook(p.stage.path)))
        unknown = (set(p.run_parameters) | set(RUN_SETTINGS)) - declared
        if unknown:
            raise PipelineError(
                f"notebook {p.stage.notebook} has no parameter(s) "
                f"{sorted(unknown)}: its parameters cell and the stage table "
                "must agree"
            )
        self._spare()  # the first stage's kernel starts while the cluster does
        if self.workers and not self.scheduler and not self.local:
            from ssm_lib.pipeline.console import kernel_env
            from ssm_lib.pipeline.parallel import local_cluster

            self.local = self.cluster.enter_context(
                local_cluster(int(self.workers), kernel_env(self.verbose))
            )

    def _spare(self, take: bool = False):
        """Start a kernel ahead when none is starting (its kill on the run's way out); with
        ``take``, hand the one started to the caller and start the next if a stage is left."""
        from ssm_lib.pipeline.kernel import SpareKernel

        with self._lock:
            if self.stopping:
                return None
            taken = self.spare if take else None
            if take:
                self.spare = None
            if self.spare is None and (self.to_start or not take):
                self.spare = SpareKernel(self.verbose)
                self.cluster.callback(self.spare.kill)
            return taken

    def stage(self, p: Planned) -> tuple[str, str, str]:
        """Run ``p``'s notebook into its entry (in the stage's own thread)."""
        import papermill as pm

        from ssm_lib.pipeline.kernel import NotebookRun

        name, registry, reports = p.stage.name, self.registry, self.reports
        with self._lock:
            bars = None
            if self.bars is not None and self.bars_owner is None:
                bars, self.bars_owner = self.bars, name
        self.log(f"{name}: running {p.stage.notebook} -> {name}/{p.id}")
        t0 = time.perf_counter()
        try:
            with registry.writer(
                name,
                p.id,
                parameters=p.parameters,
                inputs=p.inputs,
                code_hash=p.code_hash,
                code=p.code.record(),
            ) as w:
                executed = w.path / "notebook.ipynb"
                if p.stage.per_sample:
                    (w.path / PLAN_FILE).write_text(
                        json.dumps({"sample_salt": p.stage.salt(p.run_parameters, p.code_hash)})
                    )
                settings = {
                    "registry_dir": str(registry.root),
                    "output_dir": str(w.path),
                    "input_ids": json.dumps(p.inputs),
                    "workers": int(self.workers),
                    "scheduler": self.scheduler or self.local,
                    "max_failures": int(self.max_failures),
                }
                # The notebook's stderr (its per-sample tqdm bars) streams to ours as it runs;
                # Ctrl-C stops the kernel and its workers (Run.stop).
                nb = NotebookRun(
                    load_notebook(p.stage.path),  # a .py percent script, as a notebook
                    str(executed),
                    parameters={**p.run_parameters, **settings},
                    cwd=str(w.path),
                    stage=name,
                    stderr=bars,
                    verbose=self.verbose,
                    spare=self._spare(take=True),  # started while earlier stages ran
                )
                self.runs[name] = nb
                if self.stopping:  # Ctrl-C came while this stage started
                    nb.interrupt()
                try:
                    nb.run()
                except pm.PapermillExecutionError as exc:
                    if reports is not None:
                        failed_copy = reports / f"{p.stage.path.stem}.failed.ipynb"
                        failed_copy.parent.mkdir(parents=True, exist_ok=True)
                        shutil.copyfile(executed, failed_copy)
                        where = f"\nthe executed notebook is {failed_copy}"
                    else:
                        where = ""
                    # Our own errors already say what failed and what to do; others keep
                    # their type.
                    what = exc.evalue if exc.ename in USER_ERRORS else f"{exc.ename}: {exc.evalue}"
                    raise PipelineError(f"stage {name} failed: {what}{where}") from None
                canonical_notebook(
                    executed,
                    {
                        str(w.path): f"$REGISTRY/{name}/{p.id}",
                        str(registry.root): "$REGISTRY",
                        **({self.local: "$LOCAL_CLUSTER"} if self.local else {}),
                    },
                )
                status_path = w.path / STATUS_FILE
                if not status_path.is_file():
                    raise PipelineError(
                        f"stage {name}: its notebook wrote no output (no "
                        f"{STATUS_FILE}); it must end with StageContext.write"
                    )
                status = json.loads(status_path.read_text())
                status_path.unlink()
                (w.path / PLAN_FILE).unlink(missing_ok=True)
                w.samples, w.failed = status["samples"], status["failed"]
                w.computed = status.get("computed")
        finally:
            with self._lock:
                if self.bars_owner == name:
                    self.bars_owner = None
        if reports is not None:
            _export_html(w.entry.path / "notebook.ipynb", reports / f"{p.stage.path.stem}.html")
            _publish(w.entry.path, reports, p.stage.publish)
        registry.set_ref(name, "latest", p.id)
        failed = f", {len(w.failed)} failed" if w.failed else ""
        if w.computed is not None:
            failed += f"; {len(w.computed)} computed, {len(w.samples) + len(w.failed) - len(w.computed)} reused"
        kept = (
            (
                "; another run wrote the identical entry first: that one was kept and this "
                "run's copy discarded"
            )
            if w.reused
            else ""
        )
        self.log(
            f"{name}: done in {time.perf_counter() - t0:.1f} s ({len(w.samples)} samples"
            f"{failed}){kept}"
        )
        for line in refusal_lines(name, w.failed):
            self.log(line)
        return (name, p.id, "ran")


def refusal_lines(stage: str, failed: dict[str, str]) -> list[str]:
    """One line per refused sample: ``parent: refused synth_002: <reason>``. The reason drops
    the ``[parent] synth_002: `` that map_samples put in front (the line starts with both)."""
    return [
        f"{stage}: refused {sample}: {message.removeprefix(f'[{stage}] {sample}: ')}"
        for sample, message in failed.items()
    ]


def _publish(entry_path: Path, reports: Path, names) -> None:
    """Copy a stage's published files or folders from its entry into ``reports/`` (replacing
    what an earlier run put there)."""
    for name in names:
        src, dst = entry_path / name, reports / name
        if not src.exists():
            continue
        if dst.is_dir():
            shutil.rmtree(dst)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copyfile(src, dst)


def stored_samples(planned: list[Planned], registry: Registry) -> dict[str, tuple[int, int]]:
    """{per-sample stage: (samples whose part is stored, samples)} for this configuration: the
    sample keys are known before anything runs (:mod:`ssm_lib.pipeline.parts`), from stage
    00's inputs on. A stage that pools the cohort (and the ones after it) cannot be told."""
    from ssm_lib.pipeline.parts import PartStore, stage_keys

    store = PartStore(registry.root)
    keys: dict[str, dict[str, str]] = {}
    out = {}
    for p in planned:
        s = p.stage
        if not s.per_sample:
            continue
        if s.pools is not None and s.pools(p.run_parameters):
            break
        salt = s.salt(p.run_parameters, p.code_hash)
        if not s.inputs:
            if s.sources is None:
                break
            try:
                sources = s.sources(p.run_parameters)
            except Exception:  # noqa: BLE001 -- a missing folder: the run says what is wrong
                break
            mine = stage_keys(salt, {}, sources)
        else:
            if any(i not in keys for i in s.inputs):
                break
            mine = stage_keys(salt, {i: keys[i] for i in s.inputs})
        keys[s.name] = mine
        out[s.name] = (sum(store.record(s.name, k) is not None for k in mine.values()), len(mine))
    return out


def status(
    params: dict[str, dict],
    *,
    registry: Registry,
    stages: dict[str, Stage] = STAGES,
    package_dir: Path | None = None,
) -> list[tuple[str, str, str]]:
    """(stage, "fresh" | "stale", why) for each stage, comparing what this configuration would
    produce with ``<stage>/latest``: which parameter, input or code change made it stale (the
    notebook, modules and package versions that changed, when ``latest`` recorded its code)."""
    out = []
    planned = plan(params, None, stages, package_dir)
    counts = stored_samples(planned, registry)
    for p in planned:
        name = p.stage.name
        if registry.exists(name, p.id):
            out.append((name, "fresh", p.id))
            continue
        why = _why_stale(p, registry)
        if name in counts:
            stored, total = counts[name]
            why = f"{total - stored} of {total} samples to compute, {stored} stored; {why}"
        out.append((name, "stale", why))
    return out


def _why_stale(p: Planned, registry: Registry) -> str:
    """What differs between the planned entry and ``<stage>/latest``."""
    name = p.stage.name
    latest = registry.get_ref(name, "latest")
    if latest is None or not registry.exists(name, latest):
        return "never run"
    try:
        meta = registry.entry(name, latest).meta
    except RegistryError as exc:
        return f"its latest entry is unreadable ({exc})"
    why = []
    old = meta.get("parameters", {})
    for k in sorted(set(old) | set(p.parameters)):
        if old.get(k) != p.parameters.get(k):
            why.append(f"parameter {k} changed ({old.get(k)!r} -> {p.parameters.get(k)!r})")
    for k in sorted(set(meta.get("inputs", {})) | set(p.inputs)):
        if meta.get("inputs", {}).get(k) != p.inputs.get(k):
            why.append(f"input {k} changed ({meta.get('inputs', {}).get(k)} -> {p.inputs.get(k)})")
    if meta.get("code_hash") != p.code_hash:
        what = changes(meta.get("code"), p.code)
        why.append(
            "code changed (the notebook or a module it imports"
            + (f": {', '.join(what)})" if what else ")")
        )
    return "; ".join(why) or "differs from latest"
