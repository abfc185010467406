"""Benchmark (not a test): the synthetic generator's grid field, evaluated near its zero only (as
``make_aorta`` does) against evaluated at every grid point, side by side in one process.

    python benchmarks/bench_synthetic_field.py [--n 8] [--rounds 2]

For each of the first ``--n`` aortas of the default cohort, alternated ``--rounds`` times: the
seconds of :func:`ssm_lib.synthetic.generator._grid_field` (banded) and of the same grid
evaluated everywhere with ``_field_at``, and whether the two fields' flying-edges contours are
the same point for point.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ssm_lib.synthetic import generator as S


def _everywhere(p, tubes, img):
    dims = np.array(img.dimensions)
    lo, h = np.array(img.origin), p.grid_spacing
    every = np.indices(dims).reshape(3, -1).T
    blocks = S._tube_blocks(tubes, lo, h, dims)
    return S._field_at(every, lo, h, tubes, blocks, p.blend_radius)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    banded_s = full_s = 0.0
    same = 0
    for _ in range(args.rounds):
        for p in S.cohort_params(24, seed=0)[: args.n]:
            rng = np.random.default_rng(p.seed)
            _, tubes, *_ = S._build(p, rng)
            t = time.perf_counter()
            img = S._grid_field(p, tubes, rng)
            banded_s += time.perf_counter() - t
            t = time.perf_counter()
            full = _everywhere(p, tubes, img)
            full_s += time.perf_counter() - t
            ref = img.copy()
            ref.point_data["f"] = full.reshape(tuple(img.dimensions)).ravel(order="F")
            a = img.contour([0.0], scalars="f", method="flying_edges")
            b = ref.contour([0.0], scalars="f", method="flying_edges")
            same += bool(np.array_equal(a.points, b.points) and np.array_equal(a.faces, b.faces))
    calls = args.n * args.rounds
    print(
        f"{calls} fields: banded {banded_s:.2f} s, everywhere {full_s:.2f} s "
        f"(ratio {banded_s / full_s:.2f}); the same contour in {same} of {calls}"
    )


if __name__ == "__main__":
    main()
