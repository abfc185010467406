"""Stage 04, scale: every sample scaled to one centerline length (:mod:`ssm_lib.geometry.scale`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.scale import scale_mesh

#: the centerline length every sample is scaled to by default ("auto"), by kind of cohort: near
#: the mean of the embedded synthetic cohort (310 mm) and of the 20 shared real aortas after the
#: parent stage's anatomical cuts (244 mm). A fixed length, not the cohort's mean, keeps each
#: sample's scaled shape its own: adding a sample rescales no other one.
REFERENCE_MM = {"synthetic": 300.0, "files": 250.0}


def reference_length(length_mm: float, source: str) -> float:
    """The scale stage's target length in mm: ``length_mm`` when positive, the cohort mean
    when 0 (returned as 0.0: it needs every sample), the :data:`REFERENCE_MM` of the cohort's
    kind when negative ("auto")."""
    if length_mm < 0:
        return REFERENCE_MM["synthetic" if source == "synthetic" else "files"]
    return float(length_mm)


def centerline_length_task(sample: str, inputs, _arg=None) -> float:
    """One sample's parent centerline length (mm), read by a worker from its parameterize
    part: the cohort mean (``length_mm = 0``) pools these, and only they reach the kernel."""
    return float(inputs.load("parameterize")["centerline_length"].values[0])


def scale_inputs(param_ds, loops_ds, centerlines_ds) -> tuple[dict, dict, dict]:
    """Stage 04's inputs: the parameterized parents that have ostium loops (a sample whose
    loops were not mapped in stage 03 has none and is left out), their centerlines and their
    centerline lengths (mm): ``(meshes, centerlines, lengths)``, each ``{sample: ...}``."""
    from ssm_lib.io.dataset import dataset_to_centerlines, dataset_to_meshes

    with_loops = set(map(str, loops_ds["loop_sample"].values))
    meshes = {s: m for s, m in dataset_to_meshes(param_ds).items() if s in with_loops}
    lengths = dict(
        zip(
            map(str, param_ds["sample"].values),
            param_ds["centerline_length"].values.tolist(),
            strict=True,
        )
    )
    centerlines = dataset_to_centerlines(centerlines_ds)
    return meshes, {s: centerlines[s] for s in meshes}, {s: lengths[s] for s in meshes}


def scaled_datasets(
    meshes: dict,
    loops,
    centerlines: dict,
    lengths: dict,
    factors: dict,
    target: float,
    parameters: dict,
) -> dict:
    """``data`` (scaled meshes with xi, eta, patch, and the factor per sample), ``loops``
    (points scaled) and ``centerlines`` (scaled)."""
    from ssm_lib.geometry.centerline import Centerline
    from ssm_lib.io.dataset import (
        centerlines_to_dataset,
        meshes_to_dataset,
        set_provenance,
    )

    samples = list(meshes)
    origins = {s: centerlines[s].points.mean(axis=0) for s in samples}
    data = meshes_to_dataset({s: scale_mesh(meshes[s], factors[s], origins[s]) for s in samples})
    data["scale_factor"] = (
        "sample",
        np.array([factors[s] for s in samples]),
        {"units": "1", "long_name": "isotropic scale factor"},
    )
    data["scale_origin"] = (
        ("sample", "xyz"),
        np.array([origins[s] for s in samples], float).reshape(-1, 3),
        {"units": "mm", "long_name": "the point scaled about (the parent centerline's centroid)"},
    )
    data["length_before"] = (
        "sample",
        np.array([lengths[s] for s in samples]),
        {"units": "mm", "long_name": "centerline length before scaling"},
    )
    data["length_after"] = (
        "sample",
        np.array([lengths[s] * factors[s] for s in samples]),
        {"units": "mm", "long_name": "centerline length after scaling"},
    )
    data["centerline_length"] = data["length_after"]
    data.attrs["title"] = "parents scaled to one centerline length (stage 04)"
    data.attrs["target_length_mm"] = float(target)
    data.attrs["eta_max"] = 1.0
    set_provenance(data, "parameters", parameters)

    lp = loops.copy()
    ls = np.asarray(lp["loop_sample"].values, dtype=str)
    counts = lp["loop_count"].values
    per_point = np.repeat(ls, counts)
    pts = lp["loop_points"].values.copy()
    for s in samples:
        sel = per_point == s
        pts[sel] = origins[s] + factors[s] * (pts[sel] - origins[s])
    lp["loop_points"] = (lp["loop_points"].dims, pts, lp["loop_points"].attrs)
    keep = np.isin(ls, samples)
    if not keep.all():  # drop loops of samples that failed here
        from ssm_lib.io.dataset import dataset_to_ostium_loops, ostium_loops_to_dataset

        rows = [r for r in dataset_to_ostium_loops(lp) if r.sample in samples]
        extra = {
            v: np.concatenate([lp[v].values[np.repeat(keep, counts)]])
            for v in ("loop_xi", "loop_eta", "loop_distance")
            if v in lp
        }
        attrs = dict(lp.attrs)
        lp = ostium_loops_to_dataset(rows)
        for v, val in extra.items():
            lp[v] = ("loop_point", val)
        lp.attrs.update(attrs)
    cls = centerlines_to_dataset(
        {
            s: Centerline(
                origins[s] + factors[s] * (centerlines[s].points - origins[s]),
                factors[s] * centerlines[s].radius,
                factors[s] * centerlines[s].abscissa,
            )
            for s in samples
        }
    )
    return {"data": data, "loops": lp, "centerlines": cls}


def scale_task(sample: str, inputs, arg):
    """Stage 04 for one sample, in a worker: ``arg`` = (target length mm, parameters) -> (its
    datasets, {"length mm", "factor"}). A sample with no ostium loop mapped is refused."""
    from ssm_lib.errors import SampleError
    from ssm_lib.geometry.scale import scale_factors

    target, parameters = arg
    loops = inputs.load("branches", "loops")
    meshes, centerlines, lengths = scale_inputs(
        inputs.load("parameterize"), loops, inputs.load("parent", "centerlines")
    )
    if sample not in meshes:
        raise SampleError(sample, "no ostium loop was mapped to it", "see stage branches")
    factors, _ = scale_factors(lengths, target)
    datasets = scaled_datasets(meshes, loops, centerlines, lengths, factors, target, parameters)
    return datasets, {"sample": sample, "length mm": lengths[sample], "factor": factors[sample]}
