"""Benchmark (not a test): one leave-one-out model, fitted on the others (what the pca stage did
before) against taken from the Gram matrix of all shapes (what it does now), side by side.

    OMP_NUM_THREADS=1 python benchmarks/bench_loo.py [--n 96 384] [--vertices 10000]

Random shapes of ``--vertices`` rows x 4 features; 30 modes, as the pca stage's
``evaluation_modes``. The Gram's time per left-out shape includes half of computing the Gram
matrix once (two shapes are left out)."""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from sklearn.base import clone

    from ssm_lib.shape.evaluation import _loo_reconstructions
    from ssm_lib.shape.model import ShapeModel

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[96, 384])
    ap.add_argument("--vertices", type=int, default=10000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(
        "| shapes | fit of the others (s) | from the Gram matrix (s) | ratio |\n|---|---|---|---|"
    )
    for n in args.n:
        x = rng.normal(size=(n, args.vertices, 4))
        base = ShapeModel().fit(x[:10])
        t0 = time.perf_counter()
        list(_loo_reconstructions(x, base, 30, [0, 1]))
        gram = (time.perf_counter() - t0) / 2
        t0 = time.perf_counter()
        est = clone(base).set_params(n_components=30).fit(x[1:])
        est.transform(x[:1])
        fit = time.perf_counter() - t0
        print(f"| {n} | {fit:.2f} | {gram:.2f} | {fit / gram:.0f} |")


if __name__ == "__main__":
    main()
