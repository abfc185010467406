"""Benchmark (not a test): whole-aorta surfaces from model points, the two routes side by side.

    OMP_NUM_THREADS=1 python benchmarks/bench_whole.py REGISTRY [--samples 3]

On the ``pca``/``align`` entries of REGISTRY (a whole-aorta model), for each of the first
training samples rebuilt from all modes, and for the mean shape: the surface by the loft route
(each vessel lofted onto its GSDF zero contour; where two share one, the hybrid route: the other
united by manifold3d) and by the boolean route (manifold3d union of the closed parent and the
tubes, the ostium wall relaxed into a fillet), timed on one core; whether
it is manifold with the right number of open ends and no crossing triangles; the Hausdorff
distance (mm) between each vessel's seam and the model's contour; and the mean/max symmetric
distance (mm) between the two routes' surfaces.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ssm_lib.geometry.whole import surface_distance
from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.steps.pca import shapes_of_model
from ssm_lib.shape.generate import ostium_hausdorff, vessel_tubes, whole_mesh, whole_problems
from ssm_lib.shape.model import ShapeModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("registry", type=Path)
    ap.add_argument("--samples", type=int, default=3)
    args = ap.parse_args()
    reg = Registry(args.registry)
    mds = reg.entry("pca", "latest").open_dataset("data")
    model = ShapeModel.from_dataset(mds)
    al = reg.entry("align", "latest")
    shapes = shapes_of_model(
        mds, dataset_to_dense(al.open_dataset("data")), al.open_dataset("vessels")
    )
    slots, k = json.loads(mds.attrs["vessel_slots"]), int(mds.attrs["vessel_k"])
    n_xi, faces, npar = int(mds.attrs["n_xi"]), mds["grid_faces"].values, model.n_parent_
    rebuilt = model.reconstruct(shapes.X[: args.samples])
    points = [("mean", model.mean_)] + list(zip(shapes.sample_ids, rebuilt, strict=False))
    whole_mesh(points[0][1], faces, n_xi, npar, slots, k)  # imports and first-call costs
    print(
        f"{'shape':12} {'route':12} {'time s':>7} {'problems':>9} {'seam mm':>8} {'loft vs boolean mm':>20}"
    )
    for name, values in points:
        made = {}
        for route in ("loft", "boolean"):  # "loft" takes the hybrid route for a shared ostium
            t = time.perf_counter()
            surf = whole_mesh(values, faces, n_xi, npar, slots, k, route=route)
            dt = time.perf_counter() - t
            made[route] = surf
            bad = whole_problems(surf, 2 + len(slots))
            used = str(surf.field_data["route"][0])
            tubes = vessel_tubes(values, npar, slots, k)
            h = float(np.nanmax(ostium_hausdorff(surf, values[:npar], faces, tubes)))
            gap = ""
            if route == "boolean":
                d = surface_distance(made["loft"], surf)
                gap = f"{d.mean():.3f} / {d.max():.2f}"
            print(f"{name:12} {used:12} {dt:7.2f} {len(bad):9d} {h:8.2f} {gap:>20}")


if __name__ == "__main__":
    main()
