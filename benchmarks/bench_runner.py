"""Benchmark (not a test): the runner's overhead.

    python benchmarks/bench_runner.py

Measures, side by side in one run: papermill's start-up for one notebook (a trivial notebook
with the stage protocol), the cohort stage on one synthetic aorta (in-process), and a no-op
re-run of the whole pipeline through the command line (target: under 5 s).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import nbformat
import papermill as pm


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nb = nbformat.v4.new_notebook()
        nb.cells = [
            nbformat.v4.new_code_cell(
                "x: int = 1  # a parameter", metadata={"tags": ["parameters"]}
            ),
            nbformat.v4.new_code_cell("y = x + 1"),
        ]
        nb.metadata["kernelspec"] = {
            "name": "python3",
            "display_name": "Python 3",
            "language": "python",
        }
        nbformat.write(nb, tmp / "trivial.ipynb")
        starts = []
        for _ in range(3):
            t = time.perf_counter()
            pm.execute_notebook(
                str(tmp / "trivial.ipynb"),
                str(tmp / "out.ipynb"),
                parameters={"x": 2},
                progress_bar=False,
            )
            starts.append(time.perf_counter() - t)
        cmd = [
            sys.executable,
            "-m",
            "ssm_lib.cli",
            "run",
            "--synthetic",
            "1",
            "--workers",
            "0",
            "--registry",
            str(tmp / "reg"),
            "--reports",
            str(tmp / "rep"),
        ]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        first = time.perf_counter() - t
        noop = []
        for _ in range(3):
            t = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            noop.append(time.perf_counter() - t)
    print(
        f"papermill start-up + trivial notebook: {min(starts):.2f} s (best of 3; "
        f"{', '.join(f'{s:.2f}' for s in starts)})"
    )
    print(f"ssm run, cohort stage on 1 synthetic aorta (first run): {first:.2f} s")
    print(
        f"ssm run, no-op re-run of the whole pipeline: {min(noop):.2f} s (best of 3; "
        f"{', '.join(f'{s:.2f}' for s in noop)}); target < 5 s"
    )


if __name__ == "__main__":
    main()
