"""What a run prints: the stage kernels are started so that a normal run shows our own messages,
the progress bars and real errors, not the known noise of the libraries underneath.

Each known noise source is silenced where it arises, not by filtering lines afterwards (the
kernel's stderr streams to ours unfiltered, so anything unexpected is still seen):

- ipykernel's "Kernel is running over TCP without encryption": the kernel manager provisions
  CurveZMQ keys, so the channels are encrypted and the warning has no cause left
  (:func:`ssm_lib.pipeline.kernel.kernel_manager_class`).
- ipykernel's "KeyboardInterrupt caught in kernel." at some shutdowns: jupyter_client interrupts
  a kernel before shutting it down; ours does not after a finished notebook (same place).
- VTK's "bad X server connection" (twice per rendered picture): VTK probes X, then EGL, then
  OSMesa; with no display there is nothing to probe, so the kernel is told to use EGL first
  (``VTK_DEFAULT_OPENGL_WINDOW``, VTK's own runtime switch; it still falls back to OSMesa).
- tqdm's "IProgress not found": an import of ``tqdm.auto`` (pooch, under pyvista) sees a Jupyter
  kernel and looks for ipywidgets; our bars are plain text on purpose (they stream through
  papermill), so that one warning is filtered in the kernel (``PYTHONWARNINGS``).
- dask's "Compute Failed" blocks with the task's traceback, and its shutdown races ("Failed to
  communicate with scheduler during heartbeat"): the distributed loggers of the local cluster
  (scheduler in the kernel, workers in their processes) log at CRITICAL (:func:`dask_log_level`);
  a sample's failure is recorded in the entry with its reason and the runner prints it in one
  line. Its "Port 8787 is already in use" (two runs at once): the scheduler's HTTP server takes
  any free loopback port (:mod:`ssm_lib.pipeline.parallel`).

- asyncio's "Task was destroyed but it is pending! task: <... Kernel.dispatch_control() ...>"
  at some kernel exits: ipykernel's ``shutdown_request`` stops the control loop from inside the
  control task that handles it, so that task can be left pending when the process ends (a race
  in ipykernel 7, not in our code). The kernel starts with :func:`quiet_kernel_logging`, a filter
  on the ``asyncio`` logger that drops that one record, only for ipykernel's control task.

``ssm run -v`` drops the warning and logging filters and logs dask at WARNING: every library
warning in the kernel and dask's own account of a failed task are shown. The encryption, the render window and
the port are not filters and stay.
"""

from __future__ import annotations

import logging
import os
import sys

#: set in the kernel's environment by ``ssm run -v``; read by :func:`verbose`
VERBOSE_ENV = "SSM_VERBOSE"
#: the one library warning a stage kernel filters (see the module docstring)
QUIET_WARNINGS = ("ignore:IProgress not found",)


def verbose(environ=os.environ) -> bool:
    """Whether this process runs for ``ssm run -v`` (a notebook run by hand is not verbose)."""
    return environ.get(VERBOSE_ENV, "") not in ("", "0")


def dask_log_level(environ=os.environ) -> int:
    """The level of the distributed loggers of a local cluster: WARNING when verbose, else
    CRITICAL (a sample's failure is recorded per sample; the logs would repeat it with a
    traceback)."""
    return logging.WARNING if verbose(environ) else logging.CRITICAL


def kernel_env(verbose: bool, environ=os.environ, platform: str = sys.platform) -> dict[str, str]:
    """The variables a stage kernel gets on top of ``environ`` (the user's own settings win)."""
    env = {VERBOSE_ENV: "1" if verbose else "0"}
    headless = not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))
    if platform.startswith("linux") and headless and not environ.get("VTK_DEFAULT_OPENGL_WINDOW"):
        env["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
    if not verbose:
        # Later entries take precedence, so ours come last; -W error stays an error for all else.
        env["PYTHONWARNINGS"] = ",".join(
            w for w in (environ.get("PYTHONWARNINGS", ""), *QUIET_WARNINGS) if w
        )
    return env


#: the asyncio record :func:`quiet_kernel_logging` drops: ipykernel's control task, left pending
#: by its own shutdown (see the module docstring)
_KERNEL_SHUTDOWN_RACE = ("Task was destroyed but it is pending", "Kernel.dispatch_control")

#: the kernel's start-up line that installs :func:`quiet_kernel_logging` (IPython's exec_lines)
QUIET_KERNEL_ARGUMENTS = (
    "--IPKernelApp.exec_lines=['import ssm_lib.pipeline.console as _c; "
    "_c.quiet_kernel_logging(); del _c']",
)


class _DropKernelShutdownRace(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not all(part in message for part in _KERNEL_SHUTDOWN_RACE)


def quiet_kernel_logging() -> None:
    """Run in a stage kernel at start-up (not when verbose): the ``asyncio`` logger drops the
    record of ipykernel's own shutdown race; every other asyncio record is kept."""
    log = logging.getLogger("asyncio")
    if not any(isinstance(f, _DropKernelShutdownRace) for f in log.filters):
        log.addFilter(_DropKernelShutdownRace())
