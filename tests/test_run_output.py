"""What `ssm run` prints: no known library noise on a normal run, one line per refused sample,
one line and exit 130 on Ctrl-C with nothing left running, everything with -v, and a summary of
what the run made at the end."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from ssm_lib.pipeline.console import (
    QUIET_KERNEL_ARGUMENTS,
    QUIET_WARNINGS,
    dask_log_level,
    kernel_env,
    quiet_kernel_logging,
)
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import refusal_lines
from ssm_lib.pipeline.summary import run_summary

#: lines a normal run used to print that say nothing about this run (see pipeline/console.py)
NOISE = re.compile(
    r"without encryption|X server|IProgress|Compute Failed|Traceback|"
    r"KeyboardInterrupt|already in use|Failed to communicate"
)
#: a tqdm bar, as the stage kernels stream it (a line may hold several, split by \r)
BAR = re.compile(r"^\w+: +\d+%\|")


def _ssm(args: list[str], tmp_path: Path, **kw) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONWARNINGS", None)
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ssm_lib.cli",
            "run",
            *args,
            "--registry",
            str(tmp_path / "reg"),
            "--reports",
            str(tmp_path / "reports"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        **kw,
    )


def _not_bars(stderr: str) -> list[str]:
    """The stderr lines that are not progress bars (each \\r starts a bar's redraw)."""
    out = []
    for line in stderr.splitlines():
        parts = [p for p in line.split("\r") if p.strip()]
        out += [p for p in parts if not BAR.match(p)]
    return out


def _cohort_with_a_bad_mesh(folder: Path) -> Path:
    from ssm_lib import synthetic

    folder.mkdir()
    synthetic.make_aorta(synthetic.AortaParams(), "good").to_polydata().save(folder / "good.vtp")
    (folder / "bad.stl").write_text("solid x\nendsolid x\n")
    return folder


# ------------------------------------------------------------------ the library functions
def test_kernel_env_is_quiet_only_about_known_noise():
    """Headless Linux: VTK goes to EGL directly (no X probe); a display, the user's own choice
    or another platform are left alone; the one warning filter comes after the user's own and
    goes with -v; dask logs at CRITICAL unless verbose."""
    env = kernel_env(False, {}, "linux")
    assert env["VTK_DEFAULT_OPENGL_WINDOW"] == "vtkEGLRenderWindow"
    assert env["PYTHONWARNINGS"] == ",".join(QUIET_WARNINGS)
    assert "VTK_DEFAULT_OPENGL_WINDOW" not in kernel_env(False, {"DISPLAY": ":0"}, "linux")
    assert "VTK_DEFAULT_OPENGL_WINDOW" not in kernel_env(
        False, {"VTK_DEFAULT_OPENGL_WINDOW": "vtkOSOpenGLRenderWindow"}, "linux"
    )
    assert "VTK_DEFAULT_OPENGL_WINDOW" not in kernel_env(False, {}, "darwin")
    assert kernel_env(False, {"PYTHONWARNINGS": "error"}, "linux")[
        "PYTHONWARNINGS"
    ] == "error," + ",".join(QUIET_WARNINGS)
    loud = kernel_env(True, {}, "linux")
    assert "PYTHONWARNINGS" not in loud and loud["SSM_VERBOSE"] == "1"
    assert dask_log_level({"SSM_VERBOSE": "1"}) < dask_log_level({}) == 50  # CRITICAL


class Kernel:  # named as ipykernel's, whose control task its own shutdown can leave pending
    async def dispatch_control(self, future):
        await future


class Other:
    async def dispatch_control(self, future):
        await future


def _destroyed_pending_task_records(owner) -> list[str]:
    """What asyncio logs when a loop closes under a pending ``owner.dispatch_control`` task."""
    import asyncio
    import gc
    import logging

    records: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: records.append(record.getMessage())
    log = logging.getLogger("asyncio")
    log.addHandler(handler)
    try:
        loop = asyncio.new_event_loop()
        task = loop.create_task(owner.dispatch_control(loop.create_future()))
        loop.run_until_complete(asyncio.sleep(0))  # the task starts and waits
        loop.close()
        del task
        gc.collect()
    finally:
        log.removeHandler(handler)
    return records


def test_the_kernel_drops_only_ipykernels_shutdown_race(monkeypatch):
    """ipykernel 7 can leave its control task pending at shutdown; asyncio then logs "Task was
    destroyed but it is pending!" from the kernel's exit (seen once in CI). The stage kernel's
    filter drops that record for ipykernel's ``Kernel.dispatch_control`` and for nothing else."""
    import logging

    monkeypatch.setattr(logging.getLogger("asyncio"), "filters", [])
    before = _destroyed_pending_task_records(Kernel())
    assert len(before) == 1 and "Task was destroyed but it is pending" in before[0], before
    quiet_kernel_logging()
    quiet_kernel_logging()  # idempotent: one filter
    assert len(logging.getLogger("asyncio").filters) == 1
    assert _destroyed_pending_task_records(Kernel()) == []
    other = _destroyed_pending_task_records(Other())
    assert len(other) == 1 and "Other.dispatch_control" in other[0], other


def test_the_quiet_kernel_start_up_line_is_valid_python():
    """The exec_lines argument given to a quiet stage kernel parses to code that runs here."""
    import ast

    (argument,) = QUIET_KERNEL_ARGUMENTS
    name, value = argument.split("=", 1)
    assert name == "--IPKernelApp.exec_lines"
    (line,) = ast.literal_eval(value)
    exec(compile(line, "<exec_lines>", "exec"), {})


def test_refused_samples_are_one_line_each():
    """The stage's "[stage] sample: " prefix is not repeated after "stage: refused sample: "."""
    lines = refusal_lines(
        "parent",
        {"a": "[parent] a: no arch branch found. check it", "b": "a message of another form"},
    )
    assert lines == [
        "parent: refused a: no arch branch found. check it",
        "parent: refused b: a message of another form",
    ]


def test_run_summary_says_what_the_run_made(tmp_path):
    """Per stage its entry with samples in and refused and its report (when there); the
    model's first variances in %; the figures' index and the explorer when present."""
    reg = Registry(tmp_path / "reg")
    reports = tmp_path / "reports"
    ids = {}
    for stage, samples, failed in [
        ("cohort", ["a", "b", "c"], {"d": "[cohort] d: empty"}),
        ("pca", ["a", "b", "c"], {}),
    ]:
        with reg.writer(stage, parameters={"k": 1}, inputs={}, code_hash="x") as w:
            if stage == "pca":
                w.write_dataset(
                    "data",
                    xr.Dataset(
                        {"explained_variance_ratio": ("mode", np.array([0.701, 0.15, 0.07, 0.079]))}
                    ),
                )
            w.samples, w.failed = samples, failed
        ids[stage] = w.id
    (reports / "figures").mkdir(parents=True)
    (reports / "00_cohort.html").write_text("x")
    (reports / "figures" / "index.html").write_text("x")
    done = [("cohort", ids["cohort"], "fresh"), ("pca", ids["pca"], "ran")]
    text = run_summary(reg, done, reports).splitlines()
    assert text[0].split() == ["stage", "run", "entry", "samples", "refused", "report"]
    assert text[1].split() == [
        "cohort",
        "fresh",
        ids["cohort"],
        "3",
        "1",
        str(reports / "00_cohort.html"),
    ]
    assert text[2].split() == ["pca", "ran", ids["pca"], "3", "0", "-"]  # no report there
    assert text[3] == (
        "model: PC1 70.1 %, PC2 15.0 %, PC3 7.0 % of the variance (92.1 % together, 4 modes)"
    )
    assert text[4:] == [f"figures: {reports / 'figures' / 'index.html'}"]  # no explorer.html
    assert "model:" not in run_summary(reg, done[:1], None)


# ------------------------------------------------------------------ ssm run, end to end
@pytest.mark.slow
def test_a_normal_run_prints_no_known_noise(tmp_path):
    """Before: per stage the kernel's TCP warning, VTK's "bad X server connection" twice and
    tqdm's "IProgress not found". Now stderr holds the progress bars and nothing else."""
    proc = _ssm(["--synthetic", "2", "--until", "cohort", "--workers", "0"], tmp_path)
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    assert not [line for line in err.splitlines() if NOISE.search(line)], err
    assert _not_bars(err) == [], err
    assert re.search(r"^cohort +ran +[0-9a-f]{16} +2 +0 ", out, re.MULTILINE), out


@pytest.mark.slow
def test_a_refused_sample_is_one_line_and_dask_says_nothing_more(tmp_path):
    """Before: dask's "Compute Failed" block with the traceback, twice, for the broken mesh.
    Now one line names it with its reason, and the rest is progress."""
    cohort = _cohort_with_a_bad_mesh(tmp_path / "meshes")
    proc = _ssm(["--cohort", str(cohort), "--until", "cohort", "--workers", "2"], tmp_path)
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    both = out + err
    refusal = (
        "cohort: refused bad: bad.stl could not be read (no points in it). check that "
        "the file is a complete, uncorrupted mesh"
    )
    assert [line for line in both.splitlines() if "bad" in line] == [refusal], both
    assert _not_bars(err) == [], err
    assert re.search(r"^cohort +ran +[0-9a-f]{16} +1 +1 ", out, re.MULTILINE), out


@pytest.mark.slow
def test_verbose_shows_what_the_kernel_and_dask_say(tmp_path):
    """-v: the library warnings in the kernel and dask's log of the failed task are shown."""
    cohort = _cohort_with_a_bad_mesh(tmp_path / "meshes")
    proc = _ssm(["--cohort", str(cohort), "--until", "cohort", "--workers", "2", "-v"], tmp_path)
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    assert "IProgress not found" in err and "Compute Failed" in err, err
    assert out.count("cohort: refused bad: ") == 1, out


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc), the kernel and its dask workers included."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to follow the processes")
def _as_a_terminal_job() -> None:
    """In the child before exec: SIGINT as a terminal's foreground job has it (default action,
    not blocked). A child inherits an ignored or blocked SIGINT from whatever ran the tests (a
    background job of a non-interactive shell ignores it), and Python then installs no
    KeyboardInterrupt handler: the run would go on after Ctrl-C and the test would fail for a
    reason that is not the CLI's."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _sigint_state(pid: int) -> str:
    """Whether SIGINT is ignored, blocked or caught in a process, from /proc (Linux)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "unknown"
    masks = {
        k: int(v, 16)
        for k, _, v in (ln.partition(":\t") for ln in lines)
        if k in ("SigIgn", "SigBlk", "SigCgt")
    }
    bit = 1 << (signal.SIGINT - 1)
    return ", ".join(f"{k} {'yes' if m & bit else 'no'}" for k, m in masks.items())


def test_ctrl_c_stops_in_one_line_with_nothing_left(tmp_path):
    """Before: about 190 lines of nested tracebacks. Now Ctrl-C during the cohort stage (its
    dask cluster running) prints one line, exits 130, leaves no entry and no process: not the
    kernel, not a dask worker."""
    proc = _ssm(
        ["--synthetic", "2", "--until", "cohort", "--workers", "2"],
        tmp_path,
        start_new_session=True,
        preexec_fn=_as_a_terminal_job,
    )  # its own group, as a terminal's foreground job
    os.set_blocking(proc.stderr.fileno(), False)
    err, deadline = "", time.time() + 600
    while "cohort:" not in err and time.time() < deadline:  # the bar: map_samples has begun
        time.sleep(0.5)
        try:
            err += proc.stderr.read() or ""
        except (BlockingIOError, TypeError):  # nothing to read yet
            pass
    assert "cohort:" in err, err
    time.sleep(3.0)
    below = _descendants(proc.pid)
    assert len(below) >= 3, below  # the kernel and two workers at least
    state = _sigint_state(proc.pid)
    assert state in ("unknown", "SigBlk no, SigIgn no, SigCgt yes"), state  # Python catches it
    os.killpg(proc.pid, signal.SIGINT)
    os.set_blocking(proc.stderr.fileno(), True)
    _, rest = proc.communicate(timeout=120)
    err += rest
    assert proc.returncode == 130, err
    one_line = "ssm run: interrupted during stage cohort: its entry was not written"
    assert _not_bars(err) == [one_line], err
    time.sleep(1.0)
    assert [pid for pid in below if _alive(pid)] == []
    assert not (tmp_path / "reg" / "cohort").exists() or not any(
        (tmp_path / "reg" / "cohort").iterdir()
    )
    assert not [p for p in (tmp_path / "reg" / ".tmp").iterdir() if p.is_dir()]
