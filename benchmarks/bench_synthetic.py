"""Benchmark: time per synthetic aorta and vertex counts for the default cohort (target <= 10 s each).

Usage: python benchmarks/bench_synthetic.py [n] [ends]   (defaults: 24 open)
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ssm_lib.synthetic import cohort_params, make_aorta, sample_ids


def main(n: int = 24, ends: str = "open") -> None:
    times, counts = [], []
    for p, sid in zip(cohort_params(n, seed=0, ends=ends), sample_ids(n)):
        t0 = time.perf_counter()
        a = make_aorta(p, sample_id=sid)
        dt = time.perf_counter() - t0
        times.append(dt)
        counts.append(a.mesh.n_points)
        stages = " ".join(f"{k}={v:.2f}" for k, v in a.timing.items())
        print(
            f"{sid} {p.variant:7s} {dt:5.2f} s  {a.mesh.n_points:6d} points {a.mesh.n_cells:6d} faces  "
            f"ostia={len(a.ostia)}  [{stages}]",
            flush=True,
        )
    t, c = np.array(times), np.array(counts)
    print(
        f"n={n} ends={ends}: time per aorta mean {t.mean():.2f} s, max {t.max():.2f} s; "
        f"points min {c.min()}, median {int(np.median(c))}, max {c.max()}"
    )


if __name__ == "__main__":
    main(
        int(sys.argv[1]) if len(sys.argv) > 1 else 24, sys.argv[2] if len(sys.argv) > 2 else "open"
    )
