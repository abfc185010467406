"""Per-sample work in parallel through dask.distributed: one result or one error message per sample.

:func:`map_samples` runs ``func(items[sample])`` for every sample on a dask cluster (a fresh
``LocalCluster`` of worker *processes*, or an existing scheduler), and returns the results and the
per-sample errors, both keyed in the input order. A sample whose function raises is recorded with
its message; a sample whose worker process dies (``os._exit``, a segfault in VTK, the OOM killer)
is recorded as such, the dead worker is replaced by its nanny and the other samples still run.

Functions passed to :func:`map_samples` must be importable top-level functions (``module.name``,
not lambdas, closures or functions defined in ``__main__``): the workers import them by reference.
Their argument and result travel between our own processes with pickle; nothing read from user
files is unpickled here.

Why tasks are fed one per free worker thread (and not all submitted at once): when a worker
process dies, the dask scheduler counts *every* task assigned to that worker as a suspect, also
those still waiting behind the one that crashed, and with ``allowed-failures = 0`` all of them
fail with ``KilledWorker``. Keeping at most one task per worker thread makes a ``KilledWorker``
name exactly the sample that was running when the process died. A thread is free when it holds
no task of any client: two stages running at once (``ssm run --parallel-stages``) each feed
their own samples, and neither queues one behind the other's.

Why the workers' memory allocator is tuned (:func:`tune_worker_malloc`): dask's nanny starts
every worker with ``MALLOC_TRIM_THRESHOLD_=65536``, so that freed memory goes back to the system.
Setting any of glibc's thresholds also stops glibc from raising its mmap threshold as a program
goes, so every array over 128 kB is a fresh ``mmap``, faulted in page by page and unmapped again.
Our per-sample work makes and drops many such arrays: generating 16 synthetic aortas on 2
workers (``benchmarks/bench_malloc.py``), the workers' last tasks had 12.9 s of system time
(the page faults) beside 40 s of user time, against 2.0 s with glibc's defaults, and took 1.4 to
1.7 times as long.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ctypes
import functools
import os
import signal
import sys
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable
from contextlib import ExitStack, contextmanager

from tqdm import tqdm  # plain text bars: they stream to the console through papermill

from ssm_lib.pipeline.console import dask_log_level

__all__ = [
    "NoSampleLeft",
    "TooManyFailures",
    "check_failures",
    "local_cluster",
    "map_samples",
    "require_samples",
    "tune_worker_malloc",
]

#: How often (s) the feeding loop wakes up while samples wait, to notice replaced workers.
_POLL_SECONDS = 0.5
#: How long (s) samples may wait with no worker at all before they are recorded as not run.
_NO_WORKER_TIMEOUT = 60.0

_CANCELLED = (asyncio.CancelledError, concurrent.futures.CancelledError)


class TooManyFailures(RuntimeError):
    """More samples failed than ``max_failures`` allows; raised after every sample finished.

    ``.results`` ({sample: result}) and ``.failed`` ({sample: error message}) hold the full record.
    """

    def __init__(self, message: str, results: dict[str, object], failed: dict[str, str]):
        super().__init__(message)
        self.results = results
        self.failed = failed


class NoSampleLeft(RuntimeError):
    """Every sample of a stage failed: there is nothing to go on with. The message lists each
    refused sample with its reason."""


def map_samples(
    func: Callable[[object], object],
    items: dict[str, object],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    max_failures: int | None = None,
    desc: str = "",
    progress: bool = True,
    stage: str = "",
    require_one: bool = True,
    keep: Callable[[str, object], object] | None = None,
) -> tuple[dict[str, object], dict[str, str]]:
    """Run ``func(items[sample])`` for every sample; return ``({sample: result}, {sample: error})``.

    Parameters
    ----------
    func : an importable top-level function (workers import it by reference).
    items : sample id -> the argument for that sample. Both returned dicts follow this order.
    workers : number of worker processes of the LocalCluster started here (one thread each);
        default ``min(len(items), os.cpu_count())``, never more than ``len(items)``.
        ``0`` runs serially in this process without dask (for debugging); errors are still
        caught per sample.
    scheduler : address of an existing dask scheduler (or the file ``dask scheduler
        --scheduler-file`` wrote) to use instead of a LocalCluster; only
        our client is closed at the end, never the cluster. Its ``allowed-failures`` setting is
        the cluster's own: there a crashing sample may be retried before it is recorded.
    max_failures : raise :class:`TooManyFailures` (after all samples finished) when more than
        this many samples failed. ``None``: never raise.
    desc, progress : label of the tqdm bar over completed samples; ``progress=False`` hides it.
    stage : the ``[stage]`` prefix of error messages (default: the function's name).
    require_one : raise :class:`NoSampleLeft` (with every sample's reason) when samples were
        given and every one failed; ``False`` returns the failures instead.
    keep : ``keep(sample, result)`` is called on each result as it arrives, and what it returns
        is kept in its place: a stage that gathers large results (e.g. into one preallocated
        cohort array) then never holds them all twice.

    Error messages read ``[stage] sample: ExcType: message``; an exception whose message already
    starts with ``[`` (a :class:`ssm_lib.errors.SampleError`) is kept verbatim. A sample whose
    worker process died reads ``[stage] sample: the worker process running it died ...``.
    """
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0 (0 = serial, no dask), got {workers}")
    stage = stage or getattr(func, "__name__", "map_samples")
    order = list(items)
    results: dict[str, object] = {} if keep is None else _Kept(keep)
    failed: dict[str, str] = {}
    bar = tqdm(total=len(order), desc=desc or None, unit="sample", disable=not progress)
    try:
        if not order:
            pass
        elif workers == 0 and scheduler is None:
            _run_serial(func, items, stage, results, failed, bar)
        else:
            _run_dask(func, items, stage, workers, scheduler, results, failed, bar)
    finally:
        bar.close()
    results = {s: results[s] for s in order if s in results}
    failed = {s: failed[s] for s in order if s in failed}
    check_failures(stage, results, failed, max_failures)
    if require_one:
        require_samples(stage, results, failed)
    return results, failed


class _Kept(dict):
    """The results of :func:`map_samples` with ``keep``: each stored as ``keep(sample, result)``."""

    def __init__(self, keep: Callable[[str, object], object]):
        super().__init__()
        self._keep = keep

    def __setitem__(self, sample: str, result: object) -> None:
        super().__setitem__(sample, self._keep(sample, result))


def require_samples(stage: str, results: dict[str, object], failed: dict[str, str]) -> None:
    """Raise :class:`NoSampleLeft` when samples were given and none came through."""
    if failed and not results:
        listing = "\n".join(f"  {msg}" for msg in failed.values())
        raise NoSampleLeft(
            f"[{stage}] no sample left: nothing to model. All {len(failed)} "
            f"samples were refused:\n{listing}"
        )


def check_failures(
    stage: str, results: dict[str, object], failed: dict[str, str], max_failures: int | None
) -> None:
    """Raise :class:`TooManyFailures` when more than ``max_failures`` samples failed (None: never)."""
    if max_failures is not None and len(failed) > max_failures:
        listing = "\n".join(f"  {s}: {msg}" for s, msg in failed.items())
        raise TooManyFailures(
            f"[{stage}] {len(failed)} of {len(results) + len(failed)} samples failed, more than "
            f"the {max_failures} allowed:\n{listing}\n"
            f"Fix or remove these samples, or allow up to K failures with --max-failures K.",
            results,
            failed,
        )


# ------------------------------------------------------------------------------------------------
# Running


def _run_serial(func, items, stage, results, failed, bar) -> None:
    for sample, arg in items.items():
        try:
            results[sample] = func(arg)
        except Exception as exc:  # noqa: BLE001 -- recorded per sample, by design
            failed[sample] = _error_message(stage, sample, exc)
        bar.update(1)
        bar.set_postfix(failed=len(failed), refresh=False)


@contextmanager
def local_cluster(workers: int, env: dict[str, str] | None = None, timeout: float = 120.0):
    """A ``LocalCluster`` of ``workers`` processes (one thread each) for the whole of one
    ``ssm run``; yields its scheduler's address, which each stage's kernel connects to (starting
    a cluster per stage cost about 3 s each: the scheduler, the worker processes and their
    imports). ``env``: variables the cluster's processes get (the kernels' own, see
    :func:`ssm_lib.pipeline.console.kernel_env`).

    The cluster runs in a process of its own session (``python -m ssm_lib.pipeline.parallel``),
    as a kernel does: Ctrl-C in the terminal reaches the runner, which stops the stage's kernel
    (it cancels its tasks), not the workers in the middle of a task. It ends when the runner
    closes its stdin, or dies."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ssm-cluster-") as tmp:
        address_file = os.path.join(tmp, "address")
        proc = subprocess.Popen(
            [sys.executable, "-m", "ssm_lib.pipeline.parallel", str(int(workers)), address_file],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + timeout
            while not os.path.exists(address_file):
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"the local dask cluster did not start (exit {proc.poll()}); run "
                        "again with -v to see why, or give --workers 0"
                    )
                time.sleep(0.1)
            with open(address_file, encoding="utf-8") as f:
                yield f.read().strip()
        finally:
            proc.stdin.close()  # the cluster process closes the cluster and ends
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def _serve_cluster(workers: int, address_file: str) -> None:
    """The cluster process of :func:`local_cluster`: start the cluster, write its address
    (renamed into place, so it is read whole), and keep it until stdin closes."""
    import dask
    import distributed

    # Read by the Scheduler when it is created: a task whose worker died is not retried.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = _new_local_cluster(distributed, workers)
    try:
        tmp = address_file + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(cluster.scheduler_address)
        os.replace(tmp, address_file)
        sys.stdin.read()  # until the runner closes it, or dies
    finally:
        cluster.close()


def _new_local_cluster(distributed, n: int):
    # silence_logs sets the distributed loggers' level here (the scheduler) and in each
    # worker process: a sample's failure is in `failed` with its reason, and dask's own
    # "Compute Failed" block (and its shutdown races) would repeat it with a traceback.
    # The scheduler serves HTTP (health, metrics) even without a dashboard, by default on
    # 8787: a second run at the same time warned "Port 8787 is already in use". Any free
    # port on the loopback will do.
    # No MALLOC_TRIM_THRESHOLD_ in the workers' environment: glibc's defaults, as in a plain
    # Python process (see the module docstring). The nanny reads this when it is made.
    import dask

    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return distributed.LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
            silence_logs=dask_log_level(),
        )


def _run_dask(func, items, stage, workers, scheduler, results, failed, bar) -> None:
    import dask
    import distributed

    with ExitStack() as stack:
        # Read by the Scheduler when it is created: a task whose worker died is not retried.
        stack.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": 0}))
        if scheduler is not None and os.path.isfile(scheduler):  # a `dask scheduler` file
            client = stack.enter_context(
                distributed.Client(scheduler_file=scheduler, set_as_default=False)
            )
        elif scheduler is not None:
            client = stack.enter_context(distributed.Client(scheduler, set_as_default=False))
        else:
            n = min(workers or (os.cpu_count() or 1), len(items))
            cluster = stack.enter_context(_new_local_cluster(distributed, n))
            client = stack.enter_context(distributed.Client(cluster, set_as_default=False))
        # Not the global default client (dask.compute elsewhere keeps its scheduler), but the
        # current one here, which distributed.wait looks up.
        stack.enter_context(client.as_current())
        _feed(client, func, items, stage, results, failed, bar)


def _feed(client, func, items, stage, results, failed, bar) -> None:
    """Submit samples one per free worker thread, pinned to it; collect them as they complete."""
    import distributed

    pending = deque(items)
    running: dict[object, tuple[str, str]] = {}  # future -> (sample, worker address)
    no_worker_since: float | None = None
    try:
        while pending or running:
            if pending:
                for address in _free_slots(client, running):
                    if not pending:
                        break
                    sample = pending.popleft()
                    # allow_other_workers: if that worker just died, any other one will do.
                    # The key names the sample, so the scheduler's own log lines do too.
                    future = client.submit(
                        _in_worker,
                        func,
                        items[sample],
                        key=f"{stage}-{sample}-{uuid.uuid4().hex}",
                        workers=[address],
                        allow_other_workers=True,
                    )
                    running[future] = (sample, address)
            if not running and client.nthreads():  # every worker busy with others' tasks
                no_worker_since = None
                time.sleep(_POLL_SECONDS)
                continue
            if not running:  # no worker at all (yet): wait for one, but not forever
                no_worker_since = no_worker_since or time.monotonic()
                if time.monotonic() - no_worker_since > _NO_WORKER_TIMEOUT:
                    for sample in pending:
                        failed[sample] = (
                            f"[{stage}] {sample}: not run: no dask worker was "
                            f"available for {_NO_WORKER_TIMEOUT:.0f} s"
                        )
                    bar.update(len(pending))
                    return
                time.sleep(_POLL_SECONDS)
                continue
            no_worker_since = None
            try:
                done, _ = distributed.wait(
                    list(running),
                    return_when="FIRST_COMPLETED",
                    timeout=_POLL_SECONDS if pending else None,
                )
            except TimeoutError:
                continue  # look again for free (e.g. replaced) workers
            for future in done:
                sample, _ = running.pop(future)
                ok, value = _outcome(future, stage, sample)
                if ok:
                    results[sample] = value
                else:
                    failed[sample] = value
                future.release()
                bar.update(1)
                bar.set_postfix(failed=len(failed), refresh=False)
    finally:
        if running:  # interrupted: do not leave our tasks running on a shared cluster
            client.cancel(list(running))


def _in_worker(func, item):
    """One sample's ``func(item)`` in a dask worker, its allocator tuned first.

    Under dask's synchronous scheduler: anything dask-aware the sample's work calls runs in this
    thread. Without it, a dask lookup in a worker (xarray's ``to_netcdf`` asks which scheduler is
    active, to choose its file lock) makes a worker *client* connected back to the scheduler.
    Each worker then held one for the rest of the run, and closing the cluster could find that
    client's event loop already closed: "Exception ignored in Client.__del__ ... IOLoop is
    closed", a traceback per worker after Ctrl-C."""
    import dask

    tune_worker_malloc()
    with dask.config.set(scheduler="synchronous"):
        return func(item)


#: glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


@functools.cache
def tune_worker_malloc() -> bool:
    """In a worker started with dask's ``MALLOC_TRIM_THRESHOLD_`` (a ``dask worker`` started by
    hand: the run's own LocalCluster leaves it out), raise glibc's mmap threshold to 32 MiB, its
    own upper bound, and the trim threshold to 128 MiB: arrays up to 32 MiB are then reused from
    the heap instead of mapped afresh, and freed memory beyond 128 MiB at the heap's top still goes
    back. Once per process; True if it tuned anything. Not glibc (or not Linux): nothing to do."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(
            libc.mallopt(_M_MMAP_THRESHOLD, 32 * 2**20)
            and libc.mallopt(_M_TRIM_THRESHOLD, 128 * 2**20)
        )
    except (OSError, AttributeError):  # another C library
        return False


def _free_slots(client, running) -> list[str]:
    """One worker address per worker thread busy with no task at all: neither one of ours nor
    one of another client's (another stage of the same ``ssm run``, or another user of a shared
    scheduler). A task queued behind another client's on a worker whose process dies would fail
    with it (``allowed-failures`` 0) and be recorded as having died. Ours are counted from
    ``running`` too, since the scheduler may not list a task just submitted. (Two clients that
    submit in the same few milliseconds can still both take one free thread.)"""
    assigned = client.processing()  # {worker: the keys assigned to it}, every client's
    listed = {key for keys in assigned.values() for key in keys}
    unlisted = Counter(a for f, (_, a) in running.items() if f.key not in listed)
    return [
        address
        for address, nthreads in sorted(client.nthreads().items())
        for _ in range(max(0, nthreads - len(assigned.get(address, ())) - unlisted[address]))
    ]


def _outcome(future, stage: str, sample: str) -> tuple[bool, object]:
    from distributed import KilledWorker

    try:
        return True, future.result()
    except KilledWorker:
        return False, (
            f"[{stage}] {sample}: the worker process running it died (crashed or was killed)"
        )
    except _CANCELLED:
        return False, (
            f"[{stage}] {sample}: its task was cancelled (the dask cluster lost it or shut down)"
        )
    except Exception as exc:  # noqa: BLE001 -- recorded per sample, by design
        return False, _error_message(stage, sample, exc)


def _error_message(stage: str, sample: str, exc: BaseException) -> str:
    from ssm_lib.errors import SampleError

    if isinstance(exc, SampleError):  # "sample: problem. hint", labelled with the stage
        return str(exc.in_stage(stage))
    text = str(exc).strip()
    if text.startswith("["):  # already "[stage] sample: ..."
        return text
    return f"[{stage}] {sample}: {type(exc).__name__}" + (f": {text}" if text else "")


if __name__ == "__main__":  # the cluster process of local_cluster
    _serve_cluster(int(sys.argv[1]), sys.argv[2])
