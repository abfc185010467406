"""Comparisons of what a stage found with the synthetic cohort's ground truth (mm)."""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial import cKDTree

from ssm_lib.geometry.centerline import arc_length, resample


def _truth(truth_ds) -> dict[str, dict]:
    return {
        str(s): json.loads(str(j))
        for s, j in zip(truth_ds["sample"].values, truth_ds["ground_truth"].values)
    }


def centerline_error(points: np.ndarray, true_points: np.ndarray) -> tuple[float, float]:
    """(mean, max) distance (mm) from a centerline's points to the true centerline polyline
    (resampled every 0.1 mm)."""
    d, _ = cKDTree(resample(np.asarray(true_points, float), 0.1)).query(points)
    return float(d.mean()), float(d.max())


def loop_error(points: np.ndarray, true_curves: list[np.ndarray]) -> tuple[float, str]:
    """Mean distance (mm) from a loop's points to the nearest true ostium curve (closed,
    resampled every 0.1 mm), and that ostium's index."""
    best = (np.inf, -1)
    for k, c in enumerate(true_curves):
        d, _ = cKDTree(resample(np.vstack([c, c[:1]]), 0.1)).query(points)
        best = min(best, (float(d.mean()), k))
    return best


def wall_error(points: np.ndarray, true_points: np.ndarray, true_radii: np.ndarray) -> np.ndarray:
    """Distance (mm) from points to the true parent wall: | |p - c| - r | at the nearest point of
    the true centerline (a tube)."""
    tp = np.asarray(true_points, float)
    c = resample(tp, 0.2)
    r = np.interp(arc_length(c), arc_length(tp), true_radii)
    d, j = cKDTree(c).query(points)
    return np.abs(d - r[j])


def parent_errors(parents: dict, truth_ds):
    """A table per sample: centerline mean/max error, each loop's mean distance to its true
    ostium curve (worst loop), whether the branch names match the truth, and the patch's
    mean/max distance to the true parent wall (all mm)."""
    import pandas as pd

    truth = _truth(truth_ds)
    rows = []
    for sid, par in parents.items():
        if sid not in truth:
            continue
        t = truth[sid]
        tp = np.asarray(t["centerlines"]["parent"]["points"])
        tr = np.asarray(t["centerlines"]["parent"]["radii"])
        cl_mean, cl_max = centerline_error(par.centerline.points, tp)
        curves = [np.asarray(o["points"]) for o in t["ostia"]]
        names = ["+".join(o["branches"]) for o in t["ostia"]]
        pts = np.asarray(par.with_holes.points)
        errs, right = [], True
        for lp in par.loops:
            e, k = loop_error(pts[lp.vertices], curves)
            errs.append(e)
            right &= names[k] == lp.branch
        new = np.asarray(par.filled.points)[par.with_holes.n_points :]
        wall = wall_error(new, tp, tr) if len(new) else np.zeros(1)
        rows.append(
            {
                "sample": sid,
                "centerline_mean_mm": cl_mean,
                "centerline_max_mm": cl_max,
                "ostia": len(par.loops),
                "true_ostia": len(curves),
                "names_right": bool(right and len(par.loops) == len(curves)),
                "loop_mean_mm": max(errs) if errs else np.nan,
                "patch_mean_mm": float(wall.mean()),
                "patch_max_mm": float(wall.max()),
            }
        )
    return pd.DataFrame(rows).set_index("sample")


def vessel_errors(vessels: dict, truth_ds):
    """A table per (sample, branch): each head vessel's centerline mean/max distance to the
    true branch centerline and its radii's mean absolute error (mm); ``vessels`` is ``{sample:
    {branch: ssm_lib.geometry.vessels.Vessel}}`` in the frame of the cohort (not scaled)."""
    import pandas as pd

    truth = _truth(truth_ds)
    rows = []
    for sid, by_branch in vessels.items():
        if sid not in truth:
            continue
        for b, v in by_branch.items():
            tc = truth[sid]["centerlines"].get(b)
            if tc is None:
                continue
            mean, worst = centerline_error(v.points, np.asarray(tc["points"]))
            r = float(np.mean(tc["radii"]))
            rows.append(
                {
                    "sample": sid,
                    "branch": b,
                    "centerline mean mm": mean,
                    "centerline max mm": worst,
                    "radius error mm": float(np.abs(v.radius - r).mean()),
                    "length mm": v.length,
                    "stop": v.stop,
                }
            )
    return pd.DataFrame(rows)
