"""Benchmark (not a test): the vessels stage per aorta.

    OMP_NUM_THREADS=1 python benchmarks/bench_vessels.py REGISTRY

On the ``parent`` and ``scale`` entries of REGISTRY: each sample's head vessels
(:func:`ssm_lib.pipeline.steps.vessels.vessels_job`) timed on one core, best of 5 per sample;
prints the median and the largest over the samples.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.steps.vessels import vessels_job, vessels_jobs


def main() -> None:
    reg = Registry(sys.argv[1] if len(sys.argv) > 1 else "registry")
    parent = reg.entry("parent", "latest")
    jobs = vessels_jobs(
        parent.open_dataset("loops"),
        parent.open_dataset("branch_centerlines"),
        parent.open_dataset("centerlines"),
        reg.entry("scale", "latest").open_dataset("data"),
    )
    times = []
    for job in jobs.values():
        best = np.inf
        for _ in range(5):
            t = time.perf_counter()
            try:
                vessels_job(job)
            except ValueError:
                pass  # a refused sample costs the same
            best = min(best, time.perf_counter() - t)
        times.append(best)
    t = np.array(times) * 1e3
    print(
        f"{len(t)} aortas: vessels stage per aorta {np.median(t):.1f} ms (median), {t.max():.1f} ms (largest)"
    )


if __name__ == "__main__":
    main()
