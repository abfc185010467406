"""map_samples: per-sample results and errors through dask.distributed (small, ~1 s clusters)."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import dask
import pytest

from ssm_lib.errors import SampleError
from ssm_lib.pipeline.parallel import TooManyFailures, map_samples

# ------------------------------------------------------------------------------------------------
# What the workers run: top-level functions of this module. The LocalCluster's worker processes
# are spawned with this process's sys.path (where pytest put tests/), so they import
# ``test_parallel`` by reference like any package module.


def work(arg):
    """``("ok", delay, value)`` -> value after delay; ``("raise", msg)``; ``("sample_error",)``;
    ``("die",)`` kills the worker process."""
    kind = arg[0]
    if kind == "ok":
        time.sleep(arg[1])
        return arg[2]
    if kind == "raise":
        raise ValueError(arg[1])
    if kind == "sample_error":
        raise SampleError("s3", "no centerline found", "check the mesh is closed")
    if kind == "die":
        time.sleep(arg[1] if len(arg) > 1 else 0.2)
        os._exit(1)
    raise AssertionError(kind)


def worker_pid(_arg):
    return os.getpid()


def worker_malloc(_arg):
    """The worker's MALLOC_TRIM_THRESHOLD_ and whether the task's allocator tuning acted."""
    from ssm_lib.pipeline.parallel import tune_worker_malloc

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), tune_worker_malloc()


def worker_writes_netcdf(path):
    """Write a small dataset as a stage's worker does; whether the worker made a dask client."""
    import numpy as np
    import xarray as xr
    from distributed import get_worker

    xr.Dataset({"v": ("x", np.arange(3.0))}).to_netcdf(path, engine="netcdf4")
    return get_worker()._client is not None


# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_worker_writing_netcdf_makes_no_client_of_its_own(tmp_path):
    """xarray's to_netcdf looks up dask's scheduler; in a worker that lookup used to make a
    client connected back to the scheduler, held to the end of the run, whose shutdown could
    print "Exception ignored in Client.__del__ ... IOLoop is closed" after Ctrl-C (the CI
    failure of test_ctrl_c_stops_in_one_line_with_nothing_left). A sample's work runs under the
    synchronous scheduler: the file is written and no worker client exists."""
    items = {s: str(tmp_path / f"{s}.nc") for s in ("a", "b")}
    results, failed = map_samples(worker_writes_netcdf, items, workers=1, progress=False)
    assert failed == {} and results == {"a": False, "b": False}
    assert all(Path(p).stat().st_size > 0 for p in items.values())


@pytest.mark.slow
def test_results_in_input_order_with_two_workers():
    """Results come back keyed in the input order although they complete in another order,
    computed in worker processes (not this one)."""
    items = {"s1": ("ok", 0.6, 1), "s2": ("ok", 0.0, 2), "s3": ("ok", 0.3, 3), "s4": ("ok", 0.0, 4)}
    results, failed = map_samples(work, items, workers=2, progress=False, stage="t")
    assert failed == {}
    assert list(results) == ["s1", "s2", "s3", "s4"]
    assert results == {"s1": 1, "s2": 2, "s3": 3, "s4": 4}
    pids, _ = map_samples(worker_pid, {"a": 0, "b": 1}, workers=2, progress=False)
    assert os.getpid() not in pids.values()
    # keep: each result handed over as it arrives (in completion order), what it returns kept
    arrived = []
    kept, _ = map_samples(
        work, items, workers=2, progress=False, keep=lambda s, r: arrived.append(s) or -r
    )
    assert list(kept) == ["s1", "s2", "s3", "s4"] and kept["s3"] == -3
    assert sorted(arrived) == ["s1", "s2", "s3", "s4"] and arrived[-1] == "s1"  # the slowest


def test_serial_workers_zero_same_results_in_process():
    """workers=0 runs serially in this process (no dask), same ordered results and caught errors."""
    items = {"b": ("ok", 0.0, "B"), "a": ("raise", "boom"), "c": ("ok", 0.0, "C")}
    results, failed = map_samples(work, items, workers=0, progress=False, stage="t")
    assert list(results) == ["b", "c"] and results == {"b": "B", "c": "C"}
    assert failed == {"a": "[t] a: ValueError: boom"}
    pids, _ = map_samples(worker_pid, {"x": 0}, workers=0, progress=False)
    assert pids == {"x": os.getpid()}
    kept, failed = map_samples(work, items, workers=0, progress=False, keep=lambda s, r: s + r)
    assert kept == {"b": "bB", "c": "cC"} and list(failed) == ["a"]


@pytest.mark.slow
def test_raising_sample_recorded_others_succeed():
    """A sample whose function raises is recorded as "[stage] sample: Type: message"; the other
    samples still return their results; a SampleError (raised in a worker process, which knows
    the sample but not the stage) is labelled with the stage: "[stage] sample: problem. hint"."""
    items = {
        "s1": ("ok", 0.0, 1),
        "s2": ("raise", "bad mesh"),
        "s3": ("sample_error",),
        "s4": ("ok", 0.0, 4),
    }
    results, failed = map_samples(work, items, workers=2, progress=False, stage="ingest")
    assert results == {"s1": 1, "s4": 4}
    assert list(failed) == ["s2", "s3"]
    assert failed["s2"] == "[ingest] s2: ValueError: bad mesh"
    assert failed["s3"] == "[ingest] s3: no centerline found. check the mesh is closed"


@pytest.mark.slow
def test_dead_worker_recorded_others_succeed():
    """A sample whose worker process dies (os._exit) is recorded as died, is not retried, and the
    three others (including any queued behind it) still complete on the replaced worker."""
    items = {"s1": ("ok", 0.3, 1), "s2": ("die",), "s3": ("ok", 0.3, 3), "s4": ("ok", 0.3, 4)}
    results, failed = map_samples(work, items, workers=2, progress=False, stage="mesh")
    assert results == {"s1": 1, "s3": 3, "s4": 4}
    assert list(failed) == ["s2"]
    assert "worker process" in failed["s2"] and "died" in failed["s2"]
    assert failed["s2"].startswith("[mesh] s2: ")


def test_max_failures():
    """max_failures=0 with one failure raises TooManyFailures naming the sample and the flag to
    allow more, after all samples ran (full record attached); max_failures=1 does not raise."""
    items = {"s1": ("ok", 0.0, 1), "bad": ("raise", "boom"), "s3": ("ok", 0.0, 3)}
    with pytest.raises(TooManyFailures) as info:
        map_samples(work, items, workers=0, max_failures=0, progress=False, stage="t")
    msg = str(info.value)
    assert "bad" in msg and "boom" in msg and "--max-failures" in msg
    assert info.value.results == {"s1": 1, "s3": 3}
    assert info.value.failed == {"bad": "[t] bad: ValueError: boom"}
    results, failed = map_samples(work, items, workers=0, max_failures=1, progress=False)
    assert results == {"s1": 1, "s3": 3} and list(failed) == ["bad"]


@pytest.mark.slow
def test_max_failures_through_dask():
    """The TooManyFailures check also applies on the distributed path."""
    items = {"s1": ("ok", 0.0, 1), "bad": ("raise", "boom")}
    with pytest.raises(TooManyFailures, match="bad"):
        map_samples(work, items, workers=1, max_failures=0, progress=False)


@pytest.mark.slow
def test_existing_scheduler_is_used_and_left_running(monkeypatch):
    """With scheduler=address, the work runs on that cluster and only our client is closed: the
    cluster still serves a second call."""
    from distributed import LocalCluster

    # A LocalCluster with dask's defaults puts MALLOC_TRIM_THRESHOLD_ into this process's
    # environ, and every kernel a later test starts from here would inherit it (slow, see
    # ssm_lib/pipeline/parallel.py): monkeypatch takes it out again afterwards.
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)

    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 0}),
        LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
    ):
        items = {"a": ("ok", 0.0, "A"), "b": ("raise", "x")}
        for _ in range(2):
            results, failed = map_samples(
                work, items, scheduler=cluster.scheduler_address, progress=False, stage="t"
            )
            assert results == {"a": "A"} and failed == {"b": "[t] b: ValueError: x"}
        assert len(cluster.scheduler_info["workers"]) == 1


@pytest.mark.slow
def test_one_cluster_for_a_run_serves_every_call_and_keeps_dead_workers_unretried():
    """local_cluster (the one ``ssm run`` starts for all its stages, in a process of its own):
    two calls run in the same worker process; a sample whose worker dies is recorded as died,
    not retried (the cluster's allowed-failures is 0), and the next call still runs on the
    replaced worker. The cluster's workers do not see this test module, so the functions are
    builtins: ``os.readlink("/proc/self")`` is the worker's pid, ``os._exit(1)`` kills it."""
    from ssm_lib.pipeline.parallel import local_cluster

    if not Path("/proc/self").is_symlink():
        pytest.skip("needs /proc (Linux)")
    pid = {"a": "/proc/self"}
    with local_cluster(1) as address:
        first, _ = map_samples(os.readlink, pid, scheduler=address, progress=False)
        again, _ = map_samples(os.readlink, pid, scheduler=address, progress=False)
        assert first == again and int(first["a"]) != os.getpid()
        results, failed = map_samples(
            os._exit, {"s1": 1}, scheduler=address, progress=False, stage="t", require_one=False
        )
        assert results == {} and "died" in failed["s1"]
        after, _ = map_samples(os.readlink, pid, scheduler=address, progress=False)
        assert after["a"] != first["a"]  # the nanny's new process


@pytest.mark.slow
def test_a_stage_beside_one_whose_worker_dies_loses_no_sample():
    """Two stages at the same time (``ssm run --parallel-stages``) share the run's workers, each
    from its own client. A stage must not queue its sample on a worker another stage's sample
    is running on: when that sample kills its worker, the scheduler (allowed-failures 0) fails
    every task the worker held, and the innocent sample would read "the worker process running
    it died". Here one worker; stage a's sample dies after 2 s, and stage b submits its sample
    while a's runs: b's waits for a free worker (the nanny's new one) and comes through, and
    only a's is recorded as died."""
    import threading

    from ssm_lib.pipeline.parallel import local_cluster

    here = str(Path(__file__).resolve().parent)
    env = {"PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}
    out = {}

    def stage(name, items):
        out[name] = map_samples(
            work, items, scheduler=address, progress=False, stage=name, require_one=False
        )

    # Stages are kernels of their own; here they are two threads of one process, and
    # Client.as_current sets dask's process-wide config (scheduler="dask.distributed") in each:
    # interleaved, one thread's exit can leave the other's setting behind. Restored after.
    saved = dask.config.config.get("scheduler")
    try:
        with local_cluster(1, env=env) as address:
            map_samples(work, {"warm": ("ok", 0.0, 1)}, scheduler=address, progress=False)
            a = threading.Thread(target=stage, args=("a", {"crash": ("die", 2.0)}))
            a.start()
            time.sleep(1.0)  # a's sample is running on the only worker
            stage("b", {"innocent": ("ok", 0.1, "fine")})
            a.join()
    finally:
        dask.config.config.pop("scheduler", None)
        if saved is not None:
            dask.config.config["scheduler"] = saved
    assert out["b"] == ({"innocent": "fine"}, {})
    assert out["a"][0] == {} and "died" in out["a"][1]["crash"]


def test_empty_and_invalid():
    """No samples: nothing to do (no cluster); negative workers is a clear error."""
    assert map_samples(work, {}, progress=False) == ({}, {})
    with pytest.raises(ValueError, match="workers"):
        map_samples(work, {"a": ("ok", 0, 1)}, workers=-1)


@pytest.mark.slow
def test_workers_keep_glibcs_malloc_defaults():
    """The run's LocalCluster starts its workers without dask's MALLOC_TRIM_THRESHOLD_ (which
    froze glibc's mmap threshold and cost the per-sample work a third of its time in page faults,
    benchmarks/bench_malloc.py), so the workers have nothing to tune; in a process that has the
    variable (a ``dask worker`` started by hand), the tuning acts once."""
    import subprocess
    import sys

    # in a fresh process, as a run's cluster process is: a LocalCluster made with dask's
    # defaults earlier in this one (other tests) put the variable into this process's environ
    run = (
        "import test_parallel as t; from ssm_lib.pipeline.parallel import map_samples as m; "
        "r, f = m(t.worker_malloc, {'a': 0, 'b': 1}, workers=2, progress=False); "
        "print(sorted(set(r.values())), f)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", run], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "[(None, False)] {}", out.stderr[-2000:]
    code = (
        "from ssm_lib.pipeline.parallel import tune_worker_malloc as t; "
        "print(t(), t(), t.cache_info().misses)"
    )
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["True", "True", "1"], out.stderr
