"""Benchmark (not a test): the geodesic distance methods of stage gsdf, side by side on one mesh.

    python benchmarks/bench_gsdf.py [--mesh FILE] [--repeat 3] [--quick]

Mesh: the 52k-vertex CFD-prepared open mesh of saitta case 0001 (its branches still attached).
Sources: the vertices of its four branch-end boundary loops (every open boundary except the two
largest, the root inlet and the descending outlet): 223 vertices. Each method is timed cold (a new
:class:`ssm_lib.geometry.gsdf.GeodesicDistance`, so solver set-up included, as the stage pays it once per
sample; best wall and best CPU seconds of ``--repeat``; the solvers are single-threaded, so CPU
seconds are what an unshared core would take) and warm (a second query on the same object), and its
error against the exact method is given in mm: median, 99th percentile and max over all
vertices, max within 10 mm of a source. The table ends with the issue's targets.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ssm_lib.geometry.geodesics import GeodesicDistance
from ssm_lib.geometry.mesh import boundary_loops, faces_array

DEFAULT_MESH = (
    Path(__file__).resolve().parents[2]
    / "shared"
    / "data"
    / "real"
    / "saitta_vmp"
    / "saitta_0001_prepped_open_ras.vtp"
)

#: (label, method, options); the first is the reference
CONFIGS = [
    ("exact", "exact", {}),
    ("heat t=1", "heat", {"t_coef": 1.0}),
    ("heat t=0.5", "heat", {"t_coef": 0.5}),
    ("heat t=2", "heat", {"t_coef": 2.0}),
    ("heat t=1 robust", "heat", {"t_coef": 1.0, "use_robust": True}),
    ("heat t=0.5 robust", "heat", {"t_coef": 0.5, "use_robust": True}),
    ("hybrid band=20", "hybrid", {"band": 20.0}),
    ("hybrid band=10", "hybrid", {"band": 10.0}),
    ("hybrid band=40 no-extrap", "hybrid", {"band": 40.0, "extrapolate": False}),
    ("hybrid band=60 no-extrap", "hybrid", {"band": 60.0, "extrapolate": False}),
    ("fmm only (band=2 no-extrap)", "hybrid", {"band": 2.0, "extrapolate": False}),
]
QUICK = {"exact", "heat t=1", "hybrid band=20", "hybrid band=40 no-extrap"}


def _time(method, opts, points, faces, src, repeat):
    """Cold wall times, cold CPU times (list each), the warm wall time, the result, the solver."""
    cold, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        solver = GeodesicDistance(points, faces, method, **opts)
        d = solver.distance(src)
        cold.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t0 = time.perf_counter()
    solver.distance(src)
    warm = time.perf_counter() - t0
    return d, cold, cpu, warm, solver


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--mesh", type=Path, default=DEFAULT_MESH)
    ap.add_argument("--repeat", type=int, default=3, help="cold runs per method")
    ap.add_argument("--quick", action="store_true", help="only exact, heat t=1 and two hybrids")
    args = ap.parse_args()

    import pyvista as pv

    mesh = pv.read(args.mesh)
    points = np.asarray(mesh.points, dtype=np.float64)
    faces = faces_array(mesh)
    loops = sorted(boundary_loops(mesh), key=lambda lp: len(lp.point_ids))[:-2]
    src = np.concatenate([lp.point_ids for lp in loops])
    edge = np.linalg.norm(points[faces[:, 0]] - points[faces[:, 1]], axis=1)
    print(
        f"mesh {args.mesh.name}: {mesh.n_points} vertices, {len(faces)} triangles, median edge "
        f"{np.median(edge):.2f} mm; sources: {len(loops)} branch-end loops, {len(src)} vertices; "
        f"{args.repeat} cold runs each"
    )
    # warm up imports and caches so the first method is not charged for them
    GeodesicDistance(points, faces, "heat").distance(src[:3])

    rows, ref = [], None
    for label, method, opts in CONFIGS:
        if args.quick and label not in QUICK:
            continue
        d, cold, cpu, warm, solver = _time(method, opts, points, faces, src, args.repeat)
        if ref is None:
            ref = d
        err = np.abs(d - ref)
        near = ref <= 10.0
        rows.append(
            (
                label,
                min(cold),
                min(cpu),
                warm,
                np.median(err),
                np.percentile(err, 99),
                err.max(),
                err[near].max(),
                solver.exact_within_,
            )
        )
        print(f"  done {label}", flush=True)

    # the exact distance to the loop polylines (3 samples per edge) against vertex sources
    t0, c0 = time.perf_counter(), time.process_time()
    poly = GeodesicDistance(points, faces, "exact").distance_to_loops(
        [lp.point_ids for lp in loops], edge_samples=3
    )
    t_poly, c_poly = time.perf_counter() - t0, time.process_time() - c0
    diff = poly - ref

    print()
    print(
        f"{'method':30s} {'cold s':>7s} {'cpu s':>7s} {'warm s':>7s} {'med mm':>7s} "
        f"{'p99 mm':>7s} {'max mm':>7s} {'max<10mm':>8s} {'exact<=':>8s}"
    )
    for label, best, cpu, warm, e50, e99, emax, enear, within in rows:
        w = f"{within:8.1f}" if within is not None else f"{'all' if label == 'exact' else '-':>8s}"
        print(
            f"{label:30s} {best:7.2f} {cpu:7.2f} {warm:7.2f} {e50:7.3f} {e99:7.3f} {emax:7.3f} "
            f"{enear:8.3f} {w}"
        )
    print(
        f"\nexact to the loop polylines (3 samples per edge, the stage's default): {t_poly:.2f} "
        f"s wall, {c_poly:.2f} s CPU; it is below the "
        f"vertex-source distance by up to {-diff.min():.3f} mm (median {np.median(-diff):.4f} "
        f"mm; within 2 mm of a source median {np.median(-diff[ref <= 2]):.3f} mm)"
    )

    by = {r[0]: r for r in rows}
    exact_t = by["exact"][2]
    print(
        "\ntargets (issue), judged on CPU seconds (the solvers are single-threaded, so this is "
        "the wall time of an unshared core):"
    )
    print(
        f"  default (exact) no slower than 4 s: {exact_t:.2f} s -> "
        f"{'met' if exact_t <= 4.0 else 'NOT met'}"
    )
    fast = [r for r in rows if r[2] < 1.0 and r[4] < 0.5 and r[0] != "exact"]
    if fast:
        f = min(fast, key=lambda r: r[4])
        print(
            f"  fast under 1 s with median error under 0.5 mm: {f[0]} ({f[2]:.2f} s, median "
            f"{f[4]:.3f} mm, max {f[6]:.2f} mm) -> met"
        )
    else:
        print("  fast under 1 s with median error under 0.5 mm: NOT met by any method")
    h = by.get("hybrid band=20")
    if h:
        ok = h[2] < 1.5 and h[7] <= 0.1
        print(
            f"  stretch, exact to 0.1 mm in under 1.5 s: hybrid band=20 {h[2]:.2f} s, exact "
            f"(0 error) within {h[8]:.1f} mm, {h[5]:.3f} mm at the 99th percentile and "
            f"{h[6]:.3f} mm max beyond -> {'met near the ostia' if ok else 'NOT met'}"
            f"{'' if h[6] <= 0.1 else ' (not everywhere: max error above 0.1 mm far away)'}"
        )


if __name__ == "__main__":
    main()
