"""Benchmark (not a test): our remesh against scipy.interpolate.griddata (the thesis's route).

    python benchmarks/bench_remesh.py [--n-xi 100] [--n-eta 100] [--repeat 3] [--sample FILE.vtp]

Both interpolate x, y, z and gsdf (4 fields, one call) from the same ~50k-vertex parameterized
tube onto the 100 x 100 grid; printed per method: time (best of --repeat), grid nodes left empty
(NaN), and the largest and median distance (mm) of the remeshed points to the source surface.
A parent from stage 06 (point fields xi, eta, gsdf) is measured too when ``--sample`` is given or
``/tmp/parent_sample.vtp`` exists. Targets for ours: <= 0.5 s and no empty node.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import pyvista as pv
from scipy.interpolate import griddata

from ssm_lib.geometry.remesh import grid, remesh, surface_distance

DEFAULT_SAMPLE = Path("/tmp/parent_sample.vtp")


def parameterized_tube(
    n_around: int = 250,
    n_ring: int = 200,
    radius: float = 12.0,
    bend: float = 2.5,
    length: float = 300.0,
    seed: int = 0,
) -> pv.PolyData:
    """A bent tube (an arc of ``length`` mm turning by ``bend`` rad) of n_around x n_ring
    vertices with a twisted, jittered (xi, eta) map (every ring straddles the seam; eta exactly 0
    and 1 on the end loops), a mild radius variation, and a GSDF: the unrolled distance to two
    circles (negative inside)."""
    rng = np.random.default_rng(seed)
    j, k = np.arange(n_ring), np.arange(n_around)
    pos = (
        k[None]
        + rng.uniform(0.05, 0.5, n_ring)[:, None]
        + rng.uniform(-0.2, 0.2, (n_ring, n_around))
    )
    xi = ((-np.pi + 2 * np.pi * pos / n_around + np.pi) % (2 * np.pi) - np.pi).ravel()
    de = np.zeros((n_ring, n_around))
    de[1:-1] = rng.uniform(-0.3, 0.3, (n_ring - 2, n_around)) / (n_ring - 1)
    eta = (j[:, None] / (n_ring - 1) + de).ravel()
    r = radius * (1 + 0.15 * np.sin(3 * np.pi * eta) + 0.05 * np.cos(2 * xi))
    phi = eta * bend
    rc = length / bend
    c = np.c_[rc * (1 - np.cos(phi)), 0 * eta, rc * np.sin(phi)]
    nrm = np.c_[-np.cos(phi), 0 * eta, np.sin(phi)]
    b = np.c_[0 * eta, np.ones_like(eta), 0 * eta]
    pts = c + r[:, None] * (np.cos(xi)[:, None] * nrm + np.sin(xi)[:, None] * b)
    faces = grid(n_around, n_ring).faces  # the same eta-major, xi-periodic triangulation
    mesh = pv.PolyData.from_regular_faces(pts, faces)
    mesh.point_data["xi"] = xi
    mesh.point_data["eta"] = eta

    def circle(x0, e0, rho):
        dx = (xi - x0 + np.pi) % (2 * np.pi) - np.pi
        return np.hypot(radius * dx, length * (eta - e0)) - rho

    mesh.point_data["gsdf"] = np.minimum(circle(np.pi - 0.1, 0.3, 8.0), circle(0.5, 0.6, 6.0))
    return mesh


def _best(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _row(name: str, seconds: float, values: np.ndarray, mesh) -> str:
    ok = np.isfinite(values).all(axis=1)
    d = surface_distance(mesh, values[ok, :3]) if ok.any() else np.array([np.nan])
    empty = int((~ok).sum())
    return (
        f"{name:28s} {seconds:8.3f} {empty:6d} ({100 * empty / len(values):4.1f} %) "
        f"{d.max():12.3e} {np.median(d):12.3e}"
    )


def bench(mesh: pv.PolyData, label: str, n_xi: int, n_eta: int, repeat: int) -> None:
    g = grid(n_xi, n_eta)
    fields = ["x", "y", "z", "gsdf"]
    print(f"\n{label}: {mesh.n_points} vertices, {mesh.n_cells} triangles -> {n_xi} x {n_eta} grid")
    print(
        f"{'method':28s} {'time s':>8s} {'empty nodes':>13s} {'max dist mm':>12s} "
        f"{'median mm':>12s}"
    )
    t, res = _best(lambda: remesh(mesh, n_xi, n_eta, fields, check_distance=False), repeat)
    print(_row("ours (triangles in xi,eta)", t, res.values, mesh))
    t2, res2 = _best(lambda: remesh(mesh, n_xi, n_eta, fields, check_distance=True), repeat)
    print(
        f"{'  + distance check':28s} {t2:8.3f}   (reported max_distance {res2.max_distance:.3e} mm)"
    )
    src = np.c_[mesh.points, mesh.point_data["gsdf"]]
    uv = np.c_[mesh.point_data["xi"], mesh.point_data["eta"]]
    t3, vals = _best(lambda: griddata(uv, src, (g.xi, g.eta), method="linear"), repeat)
    print(_row("scipy griddata (linear)", t3, vals, mesh))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-xi", type=int, default=100)
    ap.add_argument("--n-eta", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--sample",
        type=Path,
        default=None,
        help="a parent VTP with xi, eta, gsdf (default /tmp/parent_sample.vtp if any)",
    )
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    tube = parameterized_tube()
    bench(tube, "parameterized tube", args.n_xi, args.n_eta, args.repeat)
    sample = args.sample or (DEFAULT_SAMPLE if DEFAULT_SAMPLE.exists() else None)
    if sample is not None:
        bench(pv.read(sample), str(sample), args.n_xi, args.n_eta, args.repeat)


if __name__ == "__main__":
    main()
