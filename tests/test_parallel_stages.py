"""`ssm run --parallel-stages`: stages whose inputs are made run at the same time, each kernel in
its own entry's folder, with the entries a one-after-the-other run writes; a failing stage lets the
running ones end and starts no other."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import PipelineError, resolve_parameters, run
from ssm_lib.pipeline.stages import RUN_SETTINGS, Stage


def _notebook(path: Path, body: str) -> None:
    settings = "\n".join(
        f"{k}: {type(v).__name__} = {v!r}  # run setting" for k, v in RUN_SETTINGS.items()
    )
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_code_cell(
            "meet: str = ''  # a toy parameter\nfail: bool = False  # a toy parameter\n"
            "wait: float = 0.0  # a toy parameter\nhold: float = 0.0  # a toy parameter\n"
            + settings,
            metadata={"tags": ["parameters"]},
        ),
        nbformat.v4.new_code_cell(
            "import os, time\nfrom pathlib import Path\nimport numpy as np, xarray as xr\n"
            "from ssm_lib.pipeline.context import StageContext\n" + body
        ),
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nbformat.write(nb, path)


# A sibling stage: says it started (a file in `meet`), waits at most `wait` seconds for the other
# one's file, holds on for `hold` seconds, records
# whether it met it and the kernel's working folder, and fails if asked to.
SIBLING = """
ctx = StageContext(STAGE, registry_dir, output_dir, input_ids)
ds = ctx.load('cohort')
folder = Path(meet)
(folder / STAGE).write_text('started')
deadline = time.monotonic() + wait
while not (folder / OTHER).exists() and time.monotonic() < deadline:
    time.sleep(0.05)
met = (folder / OTHER).exists()
time.sleep(hold)
if fail:
    raise RuntimeError(STAGE + ' fails on purpose')
ds = ds.assign_attrs(met=int(met), cwd=os.getcwd(), output_dir=output_dir)
ctx.write({'data': ds}, list(ds['sample'].values), {})
"""


@pytest.fixture
def siblings(tmp_path):
    """cohort, then parent and parameterize (both reading cohort only), then branches (reading
    parent)."""
    paths = {n: tmp_path / f"{n}.ipynb" for n in ("cohort", "parent", "parameterize", "branches")}
    _notebook(
        paths["cohort"],
        "ctx = StageContext('cohort', registry_dir, output_dir, input_ids)\n"
        "ds = xr.Dataset({'v': ('sample', np.arange(2.0))}, coords={'sample': ['sA', 'sB']})\n"
        "ctx.write({'data': ds}, list(ds['sample'].values), {})",
    )
    for name, other in (("parent", "parameterize"), ("parameterize", "parent")):
        _notebook(
            paths[name],
            f"STAGE, OTHER = {name!r}, {other!r}\n" + SIBLING,
        )
    _notebook(
        paths["branches"],
        "ctx = StageContext('branches', registry_dir, output_dir, input_ids)\n"
        "ds = ctx.load('parent')\nctx.write({'data': ds}, list(ds['sample'].values), {})",
    )
    defaults = {"meet": "", "fail": False, "wait": 0.0, "hold": 0.0}
    stages = {
        "cohort": Stage("cohort", str(paths["cohort"]), (), dict(defaults), "toy"),
        "parent": Stage("parent", str(paths["parent"]), ("cohort",), dict(defaults), "toy"),
        "parameterize": Stage(
            "parameterize", str(paths["parameterize"]), ("cohort",), dict(defaults), "toy"
        ),
        "branches": Stage("branches", str(paths["branches"]), ("parent",), dict(defaults), "toy"),
    }

    def go(name: str, parallel: int, fail: str = "", wait: float = 120.0, hold: str = ""):
        """Run into registry ``tmp_path/name``; siblings wait ``wait`` s for each other, and
        stage ``hold`` holds on for 5 s after."""
        meet = tmp_path / "meet"  # one path (a parameter: in the ids), emptied for each run
        shutil.rmtree(meet, ignore_errors=True)
        meet.mkdir()
        over = {
            s: {"meet": str(meet), "fail": s == fail, "wait": wait, "hold": 5.0 * (s == hold)}
            for s in stages
        }
        reg = Registry(tmp_path / name)
        done = run(
            resolve_parameters(over, stages),
            registry=reg,
            workers=0,
            reports=None,
            stages=stages,
            log=lambda *_: None,
            parallel_stages=parallel,
        )
        return reg, done

    go.root = tmp_path
    return go


@pytest.mark.slow
def test_independent_stages_run_at_the_same_time_each_in_its_own_folder(siblings):
    """With 2 parallel stages, parent and parameterize (inputs: cohort only) meet: each saw the
    other's start file while it waited. Each kernel worked in its own entry's temporary folder
    (papermill's cwd= would have moved the whole runner process between them)."""
    reg, done = siblings("together", 2)
    assert [s for s, _, state in done] == ["cohort", "parent", "parameterize", "branches"]
    assert {state for _, _, state in done} == {"ran"}
    for stage in ("parent", "parameterize"):
        attrs = reg.entry(stage, "latest").open_dataset("data").attrs
        assert attrs["met"] == 1, f"{stage} ran alone"
        assert attrs["cwd"] == attrs["output_dir"], f"{stage}'s kernel ran in {attrs['cwd']}"


@pytest.mark.slow
def test_one_stage_at_a_time_gives_the_same_entries(siblings):
    """--parallel-stages 1 runs the table in order: parent waits out its 1 s alone, and the
    stages, ids and values are the concurrent run's."""
    reg2, done2 = siblings("together", 2, wait=1.0)
    reg1, done1 = siblings("alone", 1, wait=1.0)
    assert done1 == done2  # the same stages, ids and states, in table order
    # parent ran first, and alone; parameterize, after it, found its file
    assert reg1.entry("parent", "latest").open_dataset("data").attrs["met"] == 0
    for stage in ("parent", "parameterize"):
        a = reg1.entry(stage, "latest").open_dataset("data")
        b = reg2.entry(stage, "latest").open_dataset("data")
        assert (a["v"].values == b["v"].values).all()


@pytest.mark.slow
def test_a_failing_stage_lets_its_sibling_end_and_starts_no_other(siblings):
    """parameterize fails while parent runs (parent holds on 5 s after they met): parent's
    entry is written whole, branches (after parent) does not start, nothing is left
    half-written, and the failure names parameterize."""
    with pytest.raises(PipelineError, match="stage parameterize failed: .*fails on purpose"):
        siblings("failing", 2, fail="parameterize", hold="parent")
    reg = Registry(siblings.root / "failing")
    assert reg.entry("parent", "latest").open_dataset("data").attrs["met"] == 1
    assert reg.get_ref("parameterize", "latest") is None
    assert reg.get_ref("branches", "latest") is None
    assert reg.ids("branches") == [] and reg.ids("parameterize") == []
    assert not [p for p in (reg.root / ".tmp").iterdir() if p.is_dir()]


DRIVER = """
import sys
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import resolve_parameters, run
from ssm_lib.pipeline.stages import Stage

folder, meet = sys.argv[1], sys.argv[2]
defaults = {"meet": "", "fail": False, "wait": 0.0, "hold": 0.0}
stages = {
    "cohort": Stage("cohort", folder + "/cohort.ipynb", (), dict(defaults), "toy"),
    "parent": Stage("parent", folder + "/parent.ipynb", ("cohort",), dict(defaults), "toy"),
    "parameterize": Stage(
        "parameterize", folder + "/parameterize.ipynb", ("cohort",), dict(defaults), "toy"
    ),
}
over = {s: {"meet": meet, "wait": 60.0, "hold": 600.0} for s in stages}
try:
    run(resolve_parameters(over, stages), registry=Registry(folder + "/reg"), workers=0,
        reports=None, stages=stages, log=print, parallel_stages=2)
except KeyboardInterrupt as exc:  # as ssm_lib.cli says it
    print("interrupted", exc, file=sys.stderr)
    sys.exit(130)
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to follow the processes")
def test_ctrl_c_stops_both_running_stages_and_writes_neither(siblings, tmp_path):
    """Ctrl-C while parent and parameterize both run (met, and holding on for 10 minutes): one
    line naming both, exit 130, neither entry written, no kernel left."""
    from test_run_output import _alive, _as_a_terminal_job, _descendants

    meet = tmp_path / "held"
    meet.mkdir()
    (tmp_path / "driver.py").write_text(DRIVER)
    proc = subprocess.Popen(
        [sys.executable, str(tmp_path / "driver.py"), str(tmp_path), str(meet)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_as_a_terminal_job,
    )
    deadline = time.time() + 300
    while not ((meet / "parent").exists() and (meet / "parameterize").exists()):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.2)
    below = _descendants(proc.pid)
    assert len(below) >= 2, below  # the two kernels
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted during stages parent, parameterize: their entries were not written" in err
    time.sleep(1.0)
    assert [pid for pid in below if _alive(pid)] == []
    reg = Registry(tmp_path / "reg")
    assert reg.ids("parent") == [] and reg.ids("parameterize") == []
    assert not [p for p in (reg.root / ".tmp").iterdir() if p.is_dir()]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to follow the processes")
def test_kernels_started_ahead_look_fresh_and_none_is_left(siblings, monkeypatch):
    """Each stage after the first runs in a kernel started ahead, its imports done: its notebook
    still counts its cells from 1 (the warm-up is not in the kernel's history), it works in its
    entry's folder (the first test), and once the run ends no kernel of it is left, the spare
    started for a next stage included."""
    from test_run_output import _alive, _descendants

    from ssm_lib.pipeline import kernel

    warm = []
    take = kernel.SpareKernel.take

    def counted(self, *a):
        km = take(self, *a)
        warm.append(km is not None)
        return km

    monkeypatch.setattr(kernel.SpareKernel, "take", counted)
    reg, done = siblings("counted", 2, wait=1.0)
    assert warm == [True] * 4  # every stage ran in a kernel started ahead
    for stage in ("cohort", "parent", "parameterize", "branches"):
        nb = nbformat.read(reg.entry(stage, "latest").path / "notebook.ipynb", as_version=4)
        counts = [c.execution_count for c in nb.cells if c.cell_type == "code"]
        assert counts == list(range(1, len(counts) + 1)), (stage, counts)
    time.sleep(1.0)
    kernels = [
        pid
        for pid in _descendants(os.getpid())
        if _alive(pid) and b"ipykernel" in Path(f"/proc/{pid}/cmdline").read_bytes()
    ]
    assert kernels == []
