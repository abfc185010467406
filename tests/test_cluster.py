"""`ssm run` against a dask cluster started separately, as on a cluster: `dask scheduler` and two
`dask worker` processes launched here as subprocesses (each one command, as the README gives
them), the per-sample work sent to them, and the cluster left running afterwards."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

DASK = shutil.which("dask", path=str(Path(sys.executable).parent)) or "dask"


@pytest.fixture
def cluster(tmp_path):
    """A scheduler on the loopback and 2 single-threaded workers, found through a scheduler
    file; stopped (all three processes) at the end."""
    import distributed

    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = [
        subprocess.Popen(
            [
                DASK,
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
            cwd=tmp_path,
        )
    ]
    deadline = time.monotonic() + 60
    while not sched_file.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    for i in range(2):
        procs.append(
            subprocess.Popen(
                [
                    DASK,
                    "worker",
                    "--scheduler-file",
                    str(sched_file),
                    "--nthreads",
                    "1",
                    "--name",
                    f"w{i}",
                    "--no-dashboard",
                    "--local-directory",
                    str(tmp_path / f"w{i}"),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env=env,
                cwd=tmp_path,
            )
        )
    try:
        with distributed.Client(scheduler_file=str(sched_file), timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            yield sched_file, client.scheduler.address
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_run_on_a_scheduler_and_two_workers_started_apart(cluster, tmp_path):
    """The per-sample stages' samples run as tasks of that scheduler, spread over both workers;
    the entries are whole, and the cluster still has its 2 workers after the run."""
    import distributed

    from ssm_lib.cli import main
    from ssm_lib.pipeline.registry import Registry

    sched_file, address = cluster
    reg = tmp_path / "registry"
    code = main(
        [
            "run",
            "--synthetic",
            "2",
            "--until",
            "parent",
            "--scheduler",
            str(sched_file),
            "--registry",
            str(reg),
            "--reports",
            str(tmp_path / "reports"),
        ]
    )
    assert code == 0
    r = Registry(reg)
    for stage in ("cohort", "parent"):
        meta = r.entry(stage, "latest").meta
        assert meta["samples"] == ["synth_000", "synth_001"] and meta["failed"] == {}, stage
    assert r.verify() == []

    def ours(dask_worker):
        """The keys of the tasks this worker computed (its state machine's log)."""
        return sorted({str(e[0]) for e in dask_worker.state.log if len(e) > 2 and e[2] == "memory"})

    with distributed.Client(address, timeout=30) as client:
        ran = client.run(ours)  # {worker address: keys}
        assert len(client.scheduler_info()["workers"]) == 2  # the cluster is left running
    assert len(ran) == 2 and all(ran.values()), ran  # both workers took samples
    keys = [k for ks in ran.values() for k in ks]
    for stage in ("cohort", "parent"):
        for sample in ("synth_000", "synth_001"):
            assert any(k.startswith(f"{stage}-{sample}-") for k in keys), (stage, sample, keys)
