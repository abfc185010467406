"""Stages 01 to 04 per aorta, the native route against the thesis's VMTK route, side by side.

    OMP_NUM_THREADS=1 python benchmarks/bench_preprocess.py [mesh.vtp]

On one ~50k-vertex real aorta (default ``saitta_0001_prepped_open_ras.vtp``) and on one synthetic
aorta (where the true centerline is known), it times:

- native: ingest (ends, medial paths), parent (refined centerlines, cut, fill), parameterize,
  branch mapping, scaling;
- VMTK: vmtkCenterlines (profileidlist seeding), vmtkCenterlineAttributes, vmtkBranchExtractor,
  vmtkBranchClipper, vmtkBranchMetrics;

and reports the distance between the two parent centerlines, and each against the synthetic
truth. Everything runs in this process on one core (set OMP_NUM_THREADS=1).
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

warnings.filterwarnings("ignore")
os.environ.setdefault("OMP_NUM_THREADS", "1")

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
DEFAULT = REAL / "saitta_vmp" / "saitta_0001_prepped_open_ras.vtp"


def dist(a, b):
    """Mean and max distance (mm) from the points of polyline a to polyline b (0.1 mm)."""
    from ssm_lib.geometry.centerline import resample

    d, _ = cKDTree(resample(np.asarray(b, float), 0.1)).query(a)
    return float(d.mean()), float(d.max())


def native(surface, sid):
    from ssm_lib.geometry.parent import patch_field
    from ssm_lib.geometry.scale import scale_mesh
    from ssm_lib.pipeline.steps.branches import branches_job
    from ssm_lib.pipeline.steps.ingest import ingest_surface
    from ssm_lib.pipeline.steps.parameterize import parameterize_job
    from ssm_lib.pipeline.steps.parent import parent_job

    t = {}
    t0 = time.perf_counter()
    res = ingest_surface(surface, sid)
    t["ingest"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    par, outlet_center = parent_job(
        (sid, res.aorta, "", "native", (0.0, 0.0))
    )  # the stage's own path
    t["parent"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    filled = par.filled.copy()
    filled.point_data["patch"] = patch_field(par)
    mesh, p = parameterize_job((sid, filled, par.centerline, outlet_center))
    t["parameterize"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pts = np.asarray(par.with_holes.points)
    branches_job((sid, mesh, [(lp.branch, pts[lp.point_ids]) for lp in par.loops]))
    t["branches"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scale_mesh(mesh, 1.1, par.centerline.points.mean(axis=0))
    t["scale"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    return res, par, p, t


def vmtk(surface, res, sid):
    from ssm_lib.geometry.vmtk_route import vmtk_branch_route

    ends = res.aorta.ends
    inlet = next(e for e in ends if e.role == "inlet")
    targets = [e for e in ends if e.role != "inlet"]
    out = vmtk_branch_route(res.mesh, inlet.center, [e.center for e in targets], sid)
    k = next(i for i, e in enumerate(targets) if e.role == "outlet")
    return out, out["lines"][k]


def main(path: Path):
    import pyvista as pv

    from ssm_lib import synthetic

    rows = []
    cases = [(path.stem, pv.read(path), None)]
    truth = synthetic.make_aorta(synthetic.AortaParams(), "synth_000")
    cases.append(("synth_000", truth.mesh, truth))
    for sid, surface, tr in cases:
        res, par, p, tn = native(surface, sid)
        try:
            route, vline = vmtk(surface, res, sid)
        except Exception as exc:  # VMTK fails on some meshes: that is a result too
            rows.append(
                {
                    "sample": sid,
                    "vertices": surface.n_points,
                    "native": tn,
                    "vmtk_error": str(exc),
                    "flipped": p.flipped,
                }
            )
            if tr is not None:
                rows[-1]["native_vs_truth_mm"] = dist(
                    par.centerline.points[5:-5], tr.centerlines["parent"][0]
                )
            continue
        tv = route["times"]
        cl = par.centerline.points
        inner = cl[5:-5]  # the ends are anchored differently (VMTK appends the barycentres)
        between = dist(inner, vline)
        row = {
            "sample": sid,
            "vertices": surface.n_points,
            "native": tn,
            "vmtk": tv,
            "native_vs_vmtk_mm": between,
            "flipped": p.flipped,
        }
        if tr is not None:
            true = tr.centerlines["parent"][0]
            row["native_vs_truth_mm"] = dist(inner, true)
            row["vmtk_vs_truth_mm"] = dist(vline[5:-5], true)
        rows.append(row)
    for r in rows:
        print(f"\n== {r['sample']} ({r['vertices']} vertices) ==")
        print("native (s): " + ", ".join(f"{k} {v:.2f}" for k, v in r["native"].items()))
        if "vmtk_error" in r:
            print(f"VMTK failed: {r['vmtk_error']}")
            if "native_vs_truth_mm" in r:
                print(
                    "native against the truth: mean {:.3f} / max {:.2f} mm".format(
                        *r["native_vs_truth_mm"]
                    )
                )
            continue
        print("VMTK   (s): " + ", ".join(f"{k} {v:.2f}" for k, v in r["vmtk"].items()))
        print(
            f"speed-up (VMTK route total / native total): "
            f"{r['vmtk']['total'] / r['native']['total']:.1f}x; VMTK centerlines alone / "
            f"native total: {r['vmtk']['centerlines'] / r['native']['total']:.1f}x"
        )
        print(
            "parent centerline, native to VMTK: mean %.2f mm, max %.2f mm" % r["native_vs_vmtk_mm"]
        )
        if "native_vs_truth_mm" in r:
            print(
                "against the truth: native mean %.3f / max %.2f mm; VMTK mean %.3f / max %.2f mm"
                % (*r["native_vs_truth_mm"], *r["vmtk_vs_truth_mm"])
            )
        print(f"folded triangles: {r['flipped']}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT)
