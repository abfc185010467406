"""Stage 05, vessels: each sample's head vessels from its ostia outward
(:mod:`ssm_lib.geometry.vessels`), in the frame of the scaled parent, as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.vessels import STOPS, extract_vessels, slot_order


def vessels_jobs(parent_loops, branch_centerlines, parent_centerlines, scale_ds) -> dict:
    """One job per sample the scale stage kept: ``{sample: (sample, {branch: [Centerline]},
    [(loop name, points)], parent Centerline, factor, origin)}``, all in stage 01's frame."""
    from ssm_lib.io.dataset import (
        dataset_to_branch_centerlines,
        dataset_to_centerlines,
        dataset_to_ostium_loops,
    )

    bcls = dataset_to_branch_centerlines(branch_centerlines)
    pcls = dataset_to_centerlines(parent_centerlines)
    loops: dict[str, list] = {}
    for lp in dataset_to_ostium_loops(parent_loops):
        loops.setdefault(lp.sample, []).append((lp.branch, lp.points))
    samples = [str(s) for s in scale_ds["sample"].values]
    factor = dict(zip(samples, scale_ds["scale_factor"].values.tolist(), strict=True))
    origin = dict(zip(samples, scale_ds["scale_origin"].values, strict=True))
    return {
        s: (s, bcls.get(s, {}), loops.get(s, []), pcls[s], factor[s], origin[s]) for s in samples
    }


def vessels_job(job, k: int = 24, max_length: float = 40.0, min_length: float = 5.0):
    """One sample: its vessels by the rules of :mod:`ssm_lib.geometry.vessels` (lengths in the
    input's mm), then scaled as the scale stage scaled its parent: ``{branch: Vessel}``."""
    sid, bcls, loops, parent, factor, origin = job
    found = extract_vessels(
        sid, bcls, loops, parent, k=k, max_length=max_length, min_length=min_length
    )
    return {b: v.scaled(factor, origin) for b, v in found.items()}


def vessels_datasets(done: dict, k: int, parameters: dict) -> dict:
    """``{"data": ...}`` with dims (sample, branch, point): ``points(sample, branch, point,
    xyz)`` and ``radius(sample, branch, point)`` mm; per (sample, branch) ``length``,
    ``takeoff_angle``, ``ostium_center``, ``ostium_normal``, ``stop`` and ``present``; the
    ``branch`` coordinate holds BCA, LCCA, LSA and any other slot a sample has (NaN where a
    sample has none)."""
    import xarray as xr

    from ssm_lib.io.dataset import set_provenance

    samples = list(done)
    # The three usual slots always, so that one sample's dataset has the cohort's slots (a
    # per-sample stage's parts are assembled along the sample dimension).
    branches = slot_order({"BCA", "LCCA", "LSA"} | {b for vs in done.values() for b in vs})
    n, m = len(samples), len(branches)
    pts = np.full((n, m, k, 3), np.nan)
    rad = np.full((n, m, k), np.nan)
    length = np.full((n, m), np.nan)
    angle = np.full((n, m), np.nan)
    center = np.full((n, m, 3), np.nan)
    normal = np.full((n, m, 3), np.nan)
    stop = np.full((n, m), "", dtype=object)
    shared = np.zeros((n, m), bool)
    for i, s in enumerate(samples):
        for j, b in enumerate(branches):
            v = done[s].get(b)
            if v is None:
                continue
            pts[i, j], rad[i, j], length[i, j], angle[i, j] = (
                v.points,
                v.radius,
                v.length,
                v.takeoff_angle,
            )
            center[i, j], normal[i, j], stop[i, j], shared[i, j] = (
                v.ostium_center,
                v.ostium_normal,
                v.stop,
                v.shared,
            )
    ds = xr.Dataset(
        {
            "points": (
                ("sample", "branch", "point", "xyz"),
                pts,
                {"units": "mm", "long_name": "vessel centerline, ostium outward, scaled frame"},
            ),
            "radius": (
                ("sample", "branch", "point"),
                rad,
                {"units": "mm", "long_name": "radius of the maximal inscribed sphere (capped)"},
            ),
            "length": (
                ("sample", "branch"),
                length,
                {"units": "mm", "long_name": "vessel length from its ostium (scaled)"},
            ),
            "takeoff_angle": (
                ("sample", "branch"),
                angle,
                {"units": "degree", "long_name": "angle to the parent centerline at the ostium"},
            ),
            "ostium_center": (
                ("sample", "branch", "xyz"),
                center,
                {"units": "mm", "long_name": "centroid of the ostium loop (scaled)"},
            ),
            "ostium_normal": (
                ("sample", "branch", "xyz"),
                normal,
                {"units": "1", "long_name": "unit normal of the ostium plane, into the vessel"},
            ),
            "stop": (
                ("sample", "branch"),
                stop,
                {"long_name": f"why the vessel ends where it does: {', '.join(STOPS)}"},
            ),
            "shared_ostium": (("sample", "branch"), shared, {"long_name": "ostium shared"}),
            "present": (
                ("sample", "branch"),
                np.isfinite(length),
                {"long_name": "the sample has this vessel"},
            ),
        },
        coords={
            "sample": np.array(samples, dtype=object),
            "branch": np.array(branches, dtype=object),
            "point": np.arange(k),
            "xyz": ["x", "y", "z"],
        },
        attrs={"title": "head vessels from their ostia outward (stage 05)"},
    )
    # {sample: [branches kept only to their division]}: the trunk ends where the vessel divides
    set_provenance(
        ds,
        "divisions",
        {s: [b for b, v in done[s].items() if v.stop == "division"] for s in samples},
    )
    set_provenance(ds, "parameters", parameters)
    return {"data": ds}


def dataset_to_vessels(ds) -> dict[str, dict[str, object]]:
    """The vessels of a ``vessels`` entry: ``{sample: {branch: Vessel}}`` (present ones)."""
    from ssm_lib.geometry.vessels import Vessel

    out: dict[str, dict[str, object]] = {}
    for i, s in enumerate(ds["sample"].values):
        row = {}
        for j, b in enumerate(ds["branch"].values):
            if not bool(ds["present"].values[i, j]):
                continue
            row[str(b)] = Vessel(
                str(b),
                ds["points"].values[i, j],
                ds["radius"].values[i, j],
                float(ds["length"].values[i, j]),
                ds["ostium_center"].values[i, j],
                ds["ostium_normal"].values[i, j],
                float(ds["takeoff_angle"].values[i, j]),
                str(ds["stop"].values[i, j]),
                bool(ds["shared_ostium"].values[i, j]),
            )
        out[str(s)] = row
    return out


def vessels_task(sample: str, inputs, arg):
    """Stage 05 for one sample, in a worker: ``arg`` = (k, max length, min length,
    parameters) -> (its datasets, one table row per vessel)."""
    k, max_length, min_length, parameters = arg
    job = vessels_jobs(
        inputs.load("parent", "loops"),
        inputs.load("parent", "branch_centerlines"),
        inputs.load("parent", "centerlines"),
        inputs.load("scale"),
    )[sample]
    found = vessels_job(job, k=k, max_length=max_length, min_length=min_length)
    rows = [
        {
            "sample": sample,
            "branch": b,
            "length mm": round(v.length, 1),
            "stop": v.stop,
            "takeoff deg": round(v.takeoff_angle, 1),
            "radius mm (first, last)": f"{v.radius[0]:.1f}, {v.radius[-1]:.1f}",
            "shared ostium": v.shared,
        }
        for b, v in found.items()
    ]
    return vessels_datasets({sample: found}, k, parameters), rows
