"""Benchmark (not a test): PCA of a large cohort, sklearn's full SVD against ShapeModel's "auto".

    python benchmarks/bench_pca.py [--samples 1000] [--vertices 10000] [--modes 50] [--rank 30]

Data: ``samples`` shapes of ``vertices`` x 4 features (1,000 x 40,000 by default, 320 MB), a
random rank-``rank`` signal with geometrically decaying mode variances plus isotropic noise.
Printed per method, measured side by side in one run: fit time (wall clock, and CPU time of all
threads: on a shared machine the wall time grows with the load, printed first), peak memory of
the fit (``tracemalloc``: numpy's allocations, beyond the input array), and the kept modes'
variances relative to the full SVD's: in total, for the modes above the noise floor, and the
worst mode. Targets for "auto" (randomized): under 5 s and 1 GB, kept variance within 0.1 %.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
import tracemalloc

import numpy as np
from sklearn.decomposition import PCA

from ssm_lib.shape.model import ShapeModel


def low_rank_data(n: int, v: int, rank: int, seed: int = 0) -> tuple[np.ndarray, float]:
    """(n, v, 4) float64: rank-``rank`` signal (mode sd 30 * 0.8^i mm per unit direction) plus
    N(0, 0.1^2) noise; also returns the noise variance per score (the noise floor)."""
    rng = np.random.default_rng(seed)
    p = 4 * v
    basis = np.linalg.qr(rng.standard_normal((p, rank)))[0].T  # (rank, p) orthonormal
    sd = 30.0 * np.sqrt(p / 1000) * 0.8 ** np.arange(rank)
    x = (rng.standard_normal((n, rank)) * sd) @ basis
    x += 0.1 * rng.standard_normal((n, p))
    floor = 0.01 * (np.sqrt(p) + np.sqrt(n)) ** 2 / (n - 1)  # largest noise eigenvalue
    return x.reshape(n, v, 4), floor


def measure(fn):
    gc.collect()
    tracemalloc.start()
    tracemalloc.reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return (dt, dc), peak, out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--vertices", type=int, default=10000)
    ap.add_argument("--modes", type=int, default=50)
    ap.add_argument("--rank", type=int, default=30)
    args = ap.parse_args()
    x, floor = low_rank_data(args.samples, args.vertices, args.rank)
    n, v, f = x.shape
    k = args.modes
    print(
        f"data: {n} x {v * f} ({x.nbytes / 1e6:.0f} MB), rank {args.rank} + noise, keep {k} "
        f"modes; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )

    flat = x.reshape(n, v * f)
    t_full, m_full, full = measure(lambda: PCA(n_components=k, svd_solver="full").fit(flat))
    ev_full = full.explained_variance_
    t_auto, m_auto, auto = measure(lambda: ShapeModel(n_components=k).fit(x))
    ev = auto.explained_variance_
    rel = np.abs(ev / ev_full - 1)
    signal = ev_full > 2 * floor
    print(
        f"{'method':32s} {'wall s':>7s} {'cpu s':>7s} {'peak MB':>8s} {'total var':>10s} "
        f"{'signal modes':>13s} {'worst mode':>11s}"
    )
    print(
        f"{'sklearn PCA full SVD':32s} {t_full[0]:7.2f} {t_full[1]:7.2f} {m_full / 1e6:8.0f} "
        f"{'(reference)':>10s}"
    )
    print(
        f"{'ShapeModel auto -> ' + auto.svd_solver_:32s} {t_auto[0]:7.2f} {t_auto[1]:7.2f} "
        f"{m_auto / 1e6:8.0f} "
        f"{abs(ev.sum() / ev_full.sum() - 1) * 100:9.4f}% "
        f"{rel[signal].max() * 100:12.4f}% {rel.max() * 100:10.3f}%"
    )
    print(
        f"({signal.sum()} of {k} kept modes above twice the noise floor {floor:.3g} mm2; "
        f"the others are noise, where a randomized SVD's per-mode error is largest)"
    )


if __name__ == "__main__":
    main()
