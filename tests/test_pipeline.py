"""The runner and the stage notebooks: papermill into a temporary registry, caching, staleness,
crashes and concurrency."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import papermill as pm
import pytest

from ssm_lib.pipeline.notebooks import load_notebook, notebook_parameters
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import (
    PipelineError,
    parse_overrides,
    plan,
    resolve_parameters,
    run,
    status,
)
from ssm_lib.pipeline.stages import NOTEBOOKS, RUN_SETTINGS, STAGE_NAMES, STAGES, Stage

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", list(STAGES))
def test_stage_table_matches_its_notebook(name):
    """Each stage's source is a jupytext percent script ``notebooks/NN_<stage>.py`` with exactly
    one `parameters` cell; the table's parameters are that cell's (its single declaration),
    apart from the run settings, which it declares with RUN_SETTINGS' defaults. Every line of
    the cell is `name: type = default  # help`, and papermill, on the notebook jupytext makes
    of the source, reads the same names, types, defaults and help."""
    stage = STAGES[name]
    assert stage.path.suffix == ".py" and stage.path.parent == NOTEBOOKS
    assert stage.path.name == f"{STAGE_NAMES.index(name):02d}_{name}.py"
    nb = load_notebook(stage.path)
    tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1 and tagged[0].cell_type == "code"
    declared = notebook_parameters(stage.path)
    own = {n: p.default for n, p in declared.items() if n not in RUN_SETTINGS}
    assert own == stage.parameters
    assert {n: declared[n].default for n in RUN_SETTINGS} == RUN_SETTINGS
    assert stage.help == {n: declared[n].help for n in own} and all(stage.help.values())
    for node in ast.parse(tagged[0].source).body:  # a type annotation on every parameter
        assert isinstance(node, ast.AnnAssign), ast.unparse(node)
        assert ast.unparse(node.annotation) == type(declared[node.target.id].default).__name__
    inspected = pm.inspect_notebook(nb)
    assert list(inspected) == list(declared)
    for pname, info in inspected.items():
        assert ast.literal_eval(info["default"]) == declared[pname].default, pname
        assert info["inferred_type_name"] == declared[pname].type.__name__, pname
        assert info["help"] == declared[pname].help, f"{pname} has no help comment"
    assert name in STAGE_NAMES


def test_notebook_sources_are_percent_scripts_only():
    """notebooks/ holds one .py source per stage and jupytext's config; no .ipynb is committed
    (nothing with outputs; git ignores executed copies there) and no generator keeps cells as
    strings."""
    assert sorted(p.name for p in NOTEBOOKS.glob("*.py")) == sorted(
        s.notebook for s in STAGES.values()
    )
    assert (NOTEBOOKS / "jupytext.toml").is_file()
    assert not (REPO / "tools" / "make_notebooks.py").exists()
    if (REPO / ".git").exists():
        tracked = subprocess.run(
            ["git", "-C", str(REPO), "ls-files", "notebooks"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        assert tracked and not [t for t in tracked if t.endswith(".ipynb")], tracked


def test_pca_declares_the_cohort_it_reads():
    """pca reads the synthetic truth from the cohort: cohort is a declared input, so it is in
    the pca entry's inputs and its id."""
    planned = {p.stage.name: p for p in plan(resolve_parameters())}
    assert planned["pca"].inputs == {"align": planned["align"].id, "cohort": planned["cohort"].id}


def test_parameters_are_checked():
    """Unknown stages or parameters and values of the wrong type are errors, not warnings."""
    with pytest.raises(PipelineError, match="unknown parameter cohort.sed"):
        resolve_parameters({"cohort": {"sed": 1}})
    with pytest.raises(
        PipelineError,
        match="unknown parameter pca.n; pca takes bootstrap, evaluation_modes, gsdf_weight",
    ):
        resolve_parameters({"pca": {"n": 1}})
    with pytest.raises(PipelineError, match="unknown stage 'pcaa'"):
        resolve_parameters({"pcaa": {"n": 1}})
    with pytest.raises(PipelineError, match="expected int"):
        resolve_parameters({"cohort": {"seed": "three"}})
    with pytest.raises(PipelineError, match="write stage.name=value"):
        parse_overrides(["seed=3"])
    p = resolve_parameters(parse_overrides(["cohort.seed=3", "cohort.keep_largest=true"]))
    assert p["cohort"]["seed"] == 3 and p["cohort"]["keep_largest"] is True


# ---- the real stage 00 notebook, on a small synthetic cohort


@pytest.fixture(scope="module")
def cohort_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    reg = Registry(root / "registry")
    params = resolve_parameters({"cohort": {"n_synthetic": 2}})
    log: list[str] = []
    result = run(
        params, registry=reg, until="cohort", workers=2, reports=root / "reports", log=log.append
    )
    return reg, params, result, log, root


@pytest.mark.slow
def test_cohort_notebook_writes_its_entry(cohort_run):
    """Stage 00 under papermill writes `cohort/<id>/` with its index of per-sample parts
    (parts.json: data, ragged meshes: points(point, xyz) in mm, faces(face, corner),
    point_count/face_count(sample), label(point); ends, 5 ends per aorta; truth), the executed
    notebook (with its pictures), a meta.json listing every file's sha256, the samples it
    computed and the code its id covers; refs/cohort/latest points at it and
    reports/00_cohort.html exists."""
    reg, params, result, log, root = cohort_run
    ((stage, eid, state),) = result
    assert (stage, state) == ("cohort", "ran")
    entry = reg.entry("cohort", "latest")
    assert entry.id == eid
    meta = entry.meta
    assert meta["samples"] == ["synth_000", "synth_001"] and meta["failed"] == {}
    assert set(meta["files"]) == {"parts.json", "notebook.ipynb"}
    assert entry.datasets() == ["data", "ends", "truth"]
    assert meta["computed"] == ["synth_000", "synth_001"]
    # the quick look of the cohort is in the executed notebook, not a file of the entry: the
    # entry's id does not cover the drawing code (ssm_lib.viz), so neither do its files
    assert "image/png" in (entry.path / "notebook.ipynb").read_text()
    assert "ssm_lib.viz.plotting" in meta["code"]["views"]
    assert not any(m.startswith("ssm_lib.viz") for m in meta["code"]["modules"])
    assert meta["parameters"]["n_synthetic"] == 2 and meta["inputs"] == {}
    data = entry.open_dataset("data")
    assert data["points"].dims == ("point", "xyz") and data["points"].attrs["units"] == "mm"
    assert data["faces"].dims == ("face", "corner")
    assert data["point_count"].dims == ("sample",)
    assert int(data["point_count"].sum()) == data.sizes["point"]
    assert data["label"].dims == ("point",)
    ends = entry.open_dataset("ends")
    assert ends.sizes["end"] == 10
    assert sorted(set(ends["end_role"].values)) == ["branch", "inlet", "outlet"]
    truth = json.loads(str(entry.open_dataset("truth")["ground_truth"].values[0]))
    assert {"params", "ostia", "ends"} <= set(truth)
    # stage 09 reads the known factors a few samples at a time: the same as all at once
    from ssm_lib.pipeline.registry import NoSamplesDatasetError
    from ssm_lib.pipeline.steps.pca import known_factors

    every = entry.open_dataset("truth")
    assert known_factors(entry, ["synth_001", "synth_000"], step=1) == {
        str(s): json.loads(str(j))["factors"]
        for s, j in zip(every["sample"].values, every["ground_truth"].values, strict=True)
    }

    class WithRealMeshes:  # the entry, as if synth_000 were a real mesh: no ground truth
        def open_dataset(self, name, samples):
            kept = [s for s in samples if s != "synth_000"]
            if not kept:
                raise NoSamplesDatasetError("none of the samples asked for has it")
            return entry.open_dataset(name, samples=kept)

    assert list(known_factors(WithRealMeshes(), ["synth_000", "synth_001"], step=1)) == [
        "synth_001"
    ]
    assert (root / "reports" / "00_cohort.html").stat().st_size > 10_000
    executed = nbformat.read(entry.path / "notebook.ipynb", as_version=4)
    assert any("injected-parameters" in c.metadata.get("tags", []) for c in executed.cells)


@pytest.mark.slow
def test_second_run_runs_nothing_and_same_id(cohort_run):
    """Nothing changed: the second run executes no notebook, says so, and plans the same id."""
    reg, params, result, log, root = cohort_run
    log2: list[str] = []
    again = run(
        params, registry=reg, until="cohort", workers=2, reports=root / "reports", log=log2.append
    )
    assert [state for _, _, state in again] == ["fresh"]
    assert again[0][1] == result[0][1] == plan(params)[0].id
    assert "nothing changed: no stage ran" in log2


@pytest.mark.slow
def test_status_names_the_changed_parameter(cohort_run):
    """status: the cohort ran (fresh), the later stages never did; a changed seed makes the
    cohort stale and says which parameter changed."""
    reg, params, result, log, root = cohort_run
    states = status(params, registry=reg)
    assert states[0] == ("cohort", "fresh", result[0][1])
    # the parent stage can say how many samples it will compute (none stored); the stages
    # after the per-sample ones only that they never ran
    assert states[1] == ("parent", "stale", "2 of 2 samples to compute, 0 stored; never run")
    assert all(state == "stale" and why.endswith("never run") for _, state, why in states[1:])
    changed = resolve_parameters({"cohort": {"n_synthetic": 2, "seed": 5}})
    name, state, why = status(changed, registry=reg)[0]
    assert state == "stale" and "parameter seed changed (0 -> 5)" in why


# ---- the runner's mechanics, on two toy stages (cheap notebooks)


def _toy_notebook(path: Path, body: str, params: str) -> None:
    nb = nbformat.v4.new_notebook()
    settings = "\n".join(
        f"{k}: {type(v).__name__} = {v!r}  # run setting" for k, v in RUN_SETTINGS.items()
    )
    nb.cells = [
        nbformat.v4.new_code_cell(params + "\n" + settings, metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell(
            "import numpy as np, xarray as xr\nfrom ssm_lib.pipeline.context import StageContext\n"
            + body
        ),
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nbformat.write(nb, path)


@pytest.fixture
def toy_stages(tmp_path):
    a, b = tmp_path / "a.ipynb", tmp_path / "b.ipynb"
    _toy_notebook(
        a,
        "ctx = StageContext('cohort', registry_dir, output_dir, input_ids)\n"
        "ds = xr.Dataset({'v': ('sample', np.full(2, float(scale)))}, "
        "coords={'sample': ['s0', 's1']})\n"
        "ctx.write({'data': ds}, ['s0', 's1'], {})",
        "scale: int = 1  # a toy parameter",
    )
    _toy_notebook(
        b,
        "ctx = StageContext('parent', registry_dir, output_dir, input_ids)\n"
        "ds = ctx.load('cohort') + offset\n"
        "ctx.write({'data': ds}, ['s0', 's1'], {})",
        "offset: float = 0.0  # a toy parameter",
    )
    return {
        "cohort": Stage("cohort", str(a), (), {"scale": 1}, "toy"),
        "parent": Stage("parent", str(b), ("cohort",), {"offset": 0.0}, "toy"),
    }


#: a toy stage's per-sample work: the pid of the dask worker that ran it (``os.readlink`` of
#: ``/proc/self`` is a one-argument function the kernel can send by reference)
_WORKER_PID = (
    "from ssm_lib.pipeline.parallel import map_samples\n"
    "import os\n"
    "pids, _ = map_samples(os.readlink, {'s0': '/proc/self', 's1': '/proc/self'}, "
    "workers=workers, scheduler=scheduler or None, progress=False)\n"
)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self").is_symlink(), reason="needs /proc (Linux)")
def test_one_local_cluster_serves_every_stage_of_a_run(tmp_path):
    """With workers and no scheduler, the runner starts one LocalCluster for the run: both toy
    stages' samples ran in the same worker process (one worker), not in this process, and the
    executed notebooks record the run's cluster as a placeholder, not a port."""
    a, b = tmp_path / "a.ipynb", tmp_path / "b.ipynb"
    for path, stage, load in ((a, "cohort", ""), (b, "parent", "ctx.load('cohort')\n")):
        _toy_notebook(
            path,
            f"ctx = StageContext('{stage}', registry_dir, output_dir, input_ids)\n"
            + load
            + _WORKER_PID
            + "ds = xr.Dataset({'pid': ('sample', [int(pids[s]) for s in ('s0', 's1')])}, "
            "coords={'sample': ['s0', 's1']})\n"
            "ctx.write({'data': ds}, ['s0', 's1'], {})",
            "scale: int = 1  # a toy parameter",
        )
    stages = {
        "cohort": Stage("cohort", str(a), (), {"scale": 1}, "toy"),
        "parent": Stage("parent", str(b), ("cohort",), {"scale": 1}, "toy"),
    }
    reg = Registry(tmp_path / "reg")
    done = run(
        resolve_parameters({}, stages),
        registry=reg,
        workers=1,
        reports=None,
        stages=stages,
        log=lambda *_: None,
        progress=False,
    )
    pids = [set(reg.entry(s, e).open_dataset("data")["pid"].values.tolist()) for s, e, _ in done]
    assert len(pids[0]) == 1 and pids[0] == pids[1], pids
    assert os.getpid() not in pids[0]
    for stage, eid, _ in done:
        nb = nbformat.read(reg.entry(stage, eid).path / "notebook.ipynb", as_version=4)
        assert nb.metadata["papermill"]["parameters"]["scheduler"] == "$LOCAL_CLUSTER"


@pytest.mark.slow
def test_changing_a_parameter_reruns_exactly_the_stages_after_it(tmp_path, toy_stages):
    """Change parent's parameter: only parent runs; change cohort's: both run; the downstream
    entry reads the upstream entry of the same run (by id), and status says why it was stale."""
    reg = Registry(tmp_path / "reg")

    def go(over):
        return run(
            resolve_parameters(over, toy_stages),
            registry=reg,
            workers=0,
            reports=None,
            stages=toy_stages,
            log=lambda *_: None,
        )

    first = go({})
    assert [s for *_, s in first] == ["ran", "ran"]
    assert [s for *_, s in go({"parent": {"offset": 1.5}})] == ["fresh", "ran"]
    p_stale = status(
        resolve_parameters({"cohort": {"scale": 3}}, toy_stages), registry=reg, stages=toy_stages
    )
    assert p_stale[0][1] == "stale" and "parameter scale changed (1 -> 3)" in p_stale[0][2]
    assert p_stale[1][1] == "stale" and "input cohort changed" in p_stale[1][2]
    third = go({"cohort": {"scale": 3}, "parent": {"offset": 1.5}})
    assert [s for *_, s in third] == ["ran", "ran"]
    out = reg.entry("parent", third[1][1]).open_dataset("data")
    assert out["v"].values.tolist() == [4.5, 4.5]
    assert reg.entry("parent", third[1][1]).inputs == {"cohort": third[0][1]}
    assert [s for *_, s in go({"cohort": {"scale": 3}, "parent": {"offset": 1.5}})] == [
        "fresh",
        "fresh",
    ]


def _toy_script(path: Path, body: str, params: str = "") -> None:
    """A toy stage notebook as a jupytext percent script, like the sources in notebooks/."""
    settings = "\n".join(
        f"{k}: {type(v).__name__} = {v!r}  # run setting" for k, v in RUN_SETTINGS.items()
    )
    path.write_text(
        '# %% tags=["parameters"]\n'
        + (params + "\n" if params else "")
        + settings
        + "\n\n# %%\nimport numpy as np, xarray as xr\n"
        "from ssm_lib.pipeline.context import StageContext\n" + body + "\n"
    )


def test_a_notebook_that_reads_an_undeclared_stage_fails(tmp_path):
    """A stage notebook (a .py source) that opens the entry of a stage it does not declare:
    the run fails with a message naming both stages and what to do, and registers nothing of
    that stage; with the input declared, the same notebook runs and its entry's inputs name
    the entry it read."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    _toy_script(
        a,
        "ctx = StageContext('cohort', registry_dir, output_dir, input_ids)\n"
        "ds = xr.Dataset({'v': ('sample', np.ones(2))}, coords={'sample': ['s0', 's1']})\n"
        "ctx.write({'data': ds}, ['s0', 's1'], {})",
    )
    _toy_script(
        b,
        "ctx = StageContext('parent', registry_dir, output_dir, input_ids)\n"
        "ds = ctx.load('cohort')\n"
        "ctx.write({'data': ds}, ['s0', 's1'], {})",
    )
    reg = Registry(tmp_path / "reg")
    undeclared = {
        "cohort": Stage("cohort", str(a), (), {}, "toy"),
        "parent": Stage("parent", str(b), (), {}, "toy"),
    }
    with pytest.raises(PipelineError) as info:
        run(
            resolve_parameters({}, undeclared),
            registry=reg,
            workers=0,
            reports=None,
            stages=undeclared,
            log=lambda *_: None,
        )
    assert str(info.value) == (
        "stage parent failed: stage parent read cohort, which is not a "
        "declared input: add it to the stage table (the inputs of parent "
        "in ssm_lib/pipeline/stages.py)"
    )
    assert reg.ids("parent") == []
    declared = dict(undeclared, parent=Stage("parent", str(b), ("cohort",), {}, "toy"))
    (_, cid, _), (_, pid, state) = run(
        resolve_parameters({}, declared),
        registry=reg,
        workers=0,
        reports=None,
        stages=declared,
        log=lambda *_: None,
    )
    assert state == "ran" and reg.entry("parent", pid).inputs == {"cohort": cid}


def _ssm(*args, registry: Path, **kw):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ssm_lib.cli",
            "run",
            "--synthetic",
            "2",
            "--workers",
            "0",
            "--until",
            "cohort",
            "--registry",
            str(registry),
            "--reports",
            str(registry.parent / "reports"),
            *args,
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        **kw,
    )


@pytest.mark.slow
def test_sigkill_mid_run_leaves_no_entry_and_next_run_completes(tmp_path):
    """A run killed hard while its notebook executes leaves no cohort entry (only a stale temp
    folder, which the next writer cleans); the next run completes and registers the entry."""
    registry = tmp_path / "registry"
    proc = _ssm(registry=registry)
    deadline = time.time() + 120
    while time.time() < deadline:
        tmp = registry / ".tmp"
        if tmp.is_dir() and any(p.is_dir() for p in tmp.iterdir()):
            break
        time.sleep(0.2)
    time.sleep(3.0)  # well inside the notebook: two aortas take ~10 s
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (registry / "cohort").exists() or not any((registry / "cohort").iterdir())
    out, _ = _ssm(registry=registry).communicate(timeout=300)
    assert "cohort: running" in out
    assert re.search(r"^cohort +ran +\S+ +2 +0 ", out, re.MULTILINE), out
    assert len(list((registry / "cohort").iterdir())) == 1
    assert not [p for p in (registry / ".tmp").iterdir() if p.is_dir()]


@pytest.mark.slow
def test_two_runs_at_once_both_end_correctly(tmp_path):
    """Two runs started together on one registry both succeed; one entry results (the later
    commit keeps the existing identical entry) and latest points at it."""
    registry = tmp_path / "registry"
    procs = [_ssm(registry=registry) for _ in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    entries = list((registry / "cohort").iterdir())
    assert len(entries) == 1
    assert (registry / "refs" / "cohort" / "latest").read_text().strip() == entries[0].name


@pytest.mark.slow
def test_a_bad_mesh_is_recorded_and_left_out(tmp_path):
    """A cohort folder with one good mesh and one broken file: the entry holds the good sample,
    meta.json records the broken one with its error, and the run goes on."""
    from ssm_lib import synthetic

    folder = tmp_path / "meshes"
    folder.mkdir()
    synthetic.make_aorta(synthetic.AortaParams(), "good").to_polydata().save(folder / "good.vtp")
    (folder / "broken.stl").write_text("solid x\nendsolid x\n")
    reg = Registry(tmp_path / "registry")
    run(
        resolve_parameters({"cohort": {"source": str(folder)}}),
        registry=reg,
        until="cohort",
        workers=0,
        reports=None,
        log=lambda *_: None,
    )
    meta = reg.entry("cohort", "latest").meta
    assert meta["samples"] == ["good"]
    assert set(meta["failed"]) == {"broken"} and "[cohort] broken:" in meta["failed"]["broken"]
    assert (
        meta["parameters"]["source_files"] == 2 and len(meta["parameters"]["source_sha256"]) == 64
    )


@pytest.mark.slow
def test_same_run_twice_gives_byte_identical_meta_apart_from_times(tmp_path, cohort_run):
    """The same parameters and code in a fresh registry give the same entry id, the same file
    hashes (data.nc, ends.nc, the canonicalized executed notebook, the picture) and a meta.json
    identical byte for byte except its start_time and end_time lines."""
    reg, params, result, log, root = cohort_run
    other = Registry(tmp_path / "registry")
    ((_, eid, _),) = run(
        params, registry=other, until="cohort", workers=2, reports=None, log=lambda *_: None
    )
    assert eid == result[0][1]

    def lines(r):
        text = (r.root / "cohort" / eid / "meta.json").read_text().splitlines()
        return [t for t in text if '"start_time"' not in t and '"end_time"' not in t]

    assert lines(other) == lines(reg)
