"""How ``ssm run`` executes one stage notebook: papermill with a kernel manager of ours, in a
helper thread, so that the main thread owns Ctrl-C.

Why a thread: nbclient, in the main thread, turns SIGINT into a kernel shutdown behind the
running cell, which then fails with a dead-kernel error and a stack of tracebacks from several
processes. Here the main thread catches the KeyboardInterrupt and stops the stage in order:

1. SIGINT to the kernel process alone (not its process group, which holds the dask workers):
   the running cell raises KeyboardInterrupt, and ``map_samples`` cancels its tasks and closes
   its cluster on the way out; a cell not started yet is refused by the ``on_cell_execute`` hook.
2. Wait for the notebook to end (at most :data:`GRACE_SECONDS`; a second Ctrl-C skips it).
3. SIGKILL to the kernel's process group: whatever is left of the kernel and its workers (the
   kernel runs in a session of its own, so that group holds only them).

Then :class:`StageInterrupted` propagates: the registry writer removes the entry's temporary
folder, and ``ssm run`` says in one line that it was interrupted.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

from ssm_lib.pipeline.console import QUIET_KERNEL_ARGUMENTS, kernel_env

#: how long (s) an interrupted notebook may take to close its dask cluster before it is killed
GRACE_SECONDS = 30.0


class StageInterrupted(KeyboardInterrupt):
    """Ctrl-C while a stage notebook ran; the message names the stage. Its entry was not
    written (the registry writer discards the temporary folder)."""


class _Stopping(RuntimeError):
    """Raised by the cell hook in the papermill thread: the stage is being stopped."""


class _Kernel:
    """The running kernel's process, as the main thread needs it to stop the stage."""

    def __init__(self):
        self._lock = threading.Lock()
        self.pid: int | None = None
        self.pgid: int | None = None
        self.stopping = False

    def started(self, pid: int, pgid: int | None) -> None:
        with self._lock:
            self.pid, self.pgid = pid, pgid
            late = self.stopping
        if late:  # Ctrl-C came while it started: nothing of it is wanted
            self.kill()

    def refuse_cell(self, **_) -> None:
        if self.stopping:
            raise _Stopping("interrupted")

    def interrupt(self) -> None:
        with self._lock:
            self.stopping = True
            pid = self.pid
        if pid is not None:
            _signal(os.kill, pid, signal.SIGINT)

    def kill(self) -> None:
        with self._lock:
            pgid, pid = self.pgid, self.pid
        if pgid is not None:
            _signal(os.killpg, pgid, signal.SIGKILL)
        elif pid is not None:
            _signal(os.kill, pid, signal.SIGKILL)


def _signal(send, target: int, signum: int) -> None:
    try:
        send(target, signum)
    except (ProcessLookupError, PermissionError):
        pass  # gone already


class _Stream:
    """``stderr`` as papermill writes the kernel's stream into it, remembering whether the last
    text ended a line (a progress bar cut short by Ctrl-C does not)."""

    def __init__(self, stream):
        self.stream = stream
        self.at_line_start = True

    def write(self, text: str) -> int:
        if text:
            self.at_line_start = text.endswith("\n")
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def end_line(self) -> None:
        if not self.at_line_start:
            self.write("\n")
            self.flush()


def kernel_manager_class(verbose: bool = False, kernel: _Kernel | None = None, warm=None):
    """The kernel manager papermill starts a stage kernel with (``kernel_manager_class=``):

    - CurveZMQ-encrypted channels (``transport_encryption="auto"``: when the kernelspec declares
      support, as ipykernel's does), so ipykernel has no reason to warn about plain TCP;
    - :func:`ssm_lib.pipeline.console.kernel_env` added to the kernel's environment;
    - no SIGINT to the kernel as part of shutting it down: jupyter_client sends one to stop
      running code, but after a finished notebook nothing runs, and the signal only races with
      the kernel's last message handler ("KeyboardInterrupt caught in kernel."); Ctrl-C
      interrupts explicitly (:func:`execute_notebook`);
    - unless verbose, :func:`ssm_lib.pipeline.console.quiet_kernel_logging` run at the kernel's
      start (its ``exec_lines``);
    - the kernel's process reported to ``kernel`` once started;
    - with ``warm`` (a kernel manager whose kernel runs, :class:`SpareKernel`), that manager:
      nbclient then finds its kernel started, and shuts it down at the end as its own.
    """
    from jupyter_client import AsyncKernelManager
    from traitlets import default

    class StageKernelManager(AsyncKernelManager):
        _shutting_down_quietly = False

        @default("transport_encryption")
        def _encrypted(self):
            return "auto"

        async def start_kernel(self, **kw):
            base = dict(kw.pop("env", None) or os.environ)
            if not verbose:
                kw["extra_arguments"] = [*kw.get("extra_arguments", []), *QUIET_KERNEL_ARGUMENTS]
            await super().start_kernel(env={**base, **kernel_env(verbose, base)}, **kw)
            process = getattr(self.provisioner, "process", None)
            if kernel is not None and process is not None:
                kernel.started(process.pid, getattr(self.provisioner, "pgid", None))

        async def shutdown_kernel(self, now: bool = False, restart: bool = False):
            self._shutting_down_quietly = True
            try:
                await super().shutdown_kernel(now=now, restart=restart)
            finally:
                self._shutting_down_quietly = False

        async def _async_interrupt_kernel(self):
            if not self._shutting_down_quietly:
                await super()._async_interrupt_kernel()

    if warm is not None:

        class WarmKernelManager(StageKernelManager):
            def __new__(cls, *args, **kw):  # warm is no instance of cls: not initialised again
                return warm

        return WarmKernelManager
    return StageKernelManager


#: what a kernel started ahead imports while the stage before it runs: what the stage notebooks
#: import first (numpy, scipy, pandas, xarray, ssm_lib's pipeline) and what most of them import
#: when they read their inputs, map their samples or draw (netCDF4, distributed, pyvista)
WARM_IMPORTS = (
    "import numpy, scipy, pandas, xarray, pyvista, distributed, netCDF4\n"
    "import ssm_lib.pipeline.context, ssm_lib.pipeline.parallel, ssm_lib.viz.notebook"
)
#: nbclient's own extra argument to an IPython kernel (its ``ipython_hist_file``)
_NO_HISTORY_FILE = "--HistoryManager.hist_file=:memory:"


def _execute_quietly(km, code: str, timeout: float, shown=None) -> None:
    """Run ``code`` in ``km``'s kernel outside its history (the notebook's execution counts then
    start at 1, as in a fresh kernel), through a blocking client of its own; its output goes to
    ``shown`` (default nowhere). Raises RuntimeError if the code fails."""
    from jupyter_client import BlockingKernelClient

    # as km.client() makes its own (asynchronous) client: the CurveZMQ keys as bytes
    kw = dict(km.get_connection_info(session=True), connection_file=km.connection_file, parent=km)
    for key in ("curve_publickey", "curve_secretkey"):
        if isinstance(kw.get(key), str):
            kw[key] = kw[key].encode("ascii")
    kc = BlockingKernelClient(**kw)
    kc.start_channels()
    try:
        kc.wait_for_ready(timeout=timeout)
        reply = kc.execute_interactive(
            code, store_history=False, timeout=timeout, output_hook=shown or (lambda msg: None)
        )
    finally:
        kc.stop_channels()
    if reply["content"]["status"] != "ok":
        raise RuntimeError(f"the kernel could not run {code!r}")


class SpareKernel:
    """A stage kernel started ahead of its stage, in a helper thread, with
    :data:`WARM_IMPORTS` done (without entering the kernel's history: the notebook's execution
    counts start at 1 as in a fresh kernel). :meth:`take` hands it to one stage."""

    def __init__(self, verbose: bool = False, timeout: float = 120.0):
        self.verbose, self.timeout = verbose, timeout
        self.km = None
        self._thread = threading.Thread(target=self._start, name="spare-kernel", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        from jupyter_core.utils import run_sync

        km = kernel_manager_class(self.verbose)(kernel_name="python3")
        try:
            run_sync(km.start_kernel)(extra_arguments=[_NO_HISTORY_FILE])
            _execute_quietly(km, WARM_IMPORTS, self.timeout, self._shown)
            self.km = km
        except Exception:  # noqa: BLE001 -- no spare: the stage starts its own kernel
            self._shutdown(km)

    def _shown(self, msg) -> None:
        """With verbose, what the warm-up imports print (library warnings) goes to stderr, as a
        notebook's would; otherwise nowhere."""
        if self.verbose and msg["msg_type"] == "stream":
            sys.stderr.write(msg["content"]["text"])

    def take(self, kernel: _Kernel, cwd: str):
        """The started kernel's manager, in ``cwd`` now and reported to ``kernel``; None if it
        could not be started (the stage then starts a kernel of its own)."""
        self._thread.join()
        km, self.km = self.km, None
        if km is None:
            return None
        try:
            _execute_quietly(km, f"import os as _os; _os.chdir({cwd!r}); del _os", self.timeout)
        except Exception:  # noqa: BLE001 -- the stage starts a kernel of its own
            self._shutdown(km)
            return None
        process = getattr(km.provisioner, "process", None)
        if process is not None:
            kernel.started(process.pid, getattr(km.provisioner, "pgid", None))
        return km

    def kill(self) -> None:
        """Stop the kernel unless taken (it may still be starting: waits for that)."""
        self._thread.join()
        km, self.km = self.km, None
        if km is not None:
            self._shutdown(km)

    @staticmethod
    def _shutdown(km) -> None:
        from jupyter_core.utils import run_sync

        try:
            if km.has_kernel:
                run_sync(km.shutdown_kernel)(now=True)
        except Exception:  # noqa: BLE001 -- gone already
            pass


class NotebookRun:
    """One stage notebook's ``papermill.execute_notebook`` of ``source`` into ``output`` (the
    kernel's stderr, with the progress bars, streams to ``stderr`` unless None).

    :meth:`run` executes it in the calling thread, which must not be the main one (see the
    module docstring); the main thread stops it with :meth:`interrupt`, then :meth:`kill`. With
    ``spare``, the notebook runs in that kernel (started ahead) when it could be started.
    :meth:`run` raises what papermill raises, or :class:`StageInterrupted` once stopped."""

    def __init__(
        self,
        source,
        output: str,
        *,
        parameters: dict,
        cwd: str,
        stage: str,
        stderr=None,
        verbose: bool = False,
        spare: SpareKernel | None = None,
    ):
        self.source, self.output, self.parameters, self.cwd = source, output, parameters, cwd
        self.spare = spare
        self.stage, self.verbose = stage, verbose
        self.stderr = stderr if stderr is None or isinstance(stderr, _Stream) else _Stream(stderr)
        self.kernel = _Kernel()

    def run(self) -> None:
        import papermill as pm

        try:
            warm = self.spare.take(self.kernel, os.path.abspath(self.cwd)) if self.spare else None
            pm.execute_notebook(
                self.source,
                os.path.abspath(self.output),
                parameters=self.parameters,
                progress_bar=False,
                # the kernel starts in cwd (nbclient's resources path); papermill's own cwd=
                # would chdir this whole process, which another stage's thread shares
                resources={"metadata": {"path": os.path.abspath(self.cwd)}},
                stderr_file=self.stderr,
                kernel_manager_class=kernel_manager_class(self.verbose, self.kernel, warm),
                on_cell_execute=self.kernel.refuse_cell,
            )
        except BaseException:
            if self.kernel.stopping:
                raise StageInterrupted(
                    f"during stage {self.stage}: its entry was not written"
                ) from None
            raise

    def interrupt(self) -> None:
        """SIGINT to the kernel alone; no cell starts after it."""
        self.kernel.interrupt()

    def kill(self) -> None:
        """SIGKILL to the kernel's process group (the kernel and what it started)."""
        self.kernel.kill()


def stop_runs(runs, done: threading.Event | None, grace: float = GRACE_SECONDS) -> None:
    """Stop notebook runs in order (module docstring): interrupt each, wait until ``done`` is
    set (at most ``grace`` seconds; a second Ctrl-C skips it), then kill what is left."""
    for r in runs:
        r.interrupt()
    if done is not None:
        try:
            done.wait(grace)
        except KeyboardInterrupt:
            pass  # a second Ctrl-C: do not wait for the clusters to close
    for r in runs:
        r.kill()


def execute_notebook(source, output: str, *, grace: float = GRACE_SECONDS, **kw) -> None:
    """:class:`NotebookRun` of one notebook (``kw``: its keywords) from the main thread: it runs
    in a helper thread, and Ctrl-C stops it (raising :class:`StageInterrupted` once the kernel
    and its workers are gone); otherwise raises what papermill raises."""
    nb = NotebookRun(source, output, **kw)
    stage = nb.stage
    outcome: dict[str, BaseException] = {}

    def work() -> None:
        try:
            nb.run()
        except BaseException as exc:  # noqa: BLE001 -- handed to the main thread
            outcome["error"] = exc
        finally:
            done.set()

    # The main thread waits on an Event, not on Thread.join: a join that Ctrl-C interrupts
    # can leave the thread reported dead while it runs (CPython gh-90882), and the kernel was
    # then killed at once instead of given its grace to stop.
    done = threading.Event()
    thread = threading.Thread(target=work, name=f"papermill-{stage}", daemon=True)
    thread.start()
    try:
        while not done.wait(0.2):
            pass
    except KeyboardInterrupt:
        stop_runs([nb], done, grace)
        done.wait(10.0)
        if nb.stderr is not None:
            nb.stderr.end_line()
        raise StageInterrupted(f"during stage {stage}: its entry was not written") from None
    if "error" in outcome:
        raise outcome["error"]
