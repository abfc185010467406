"""Stage 08, align: generalized Procrustes over the remeshed cohort (:mod:`ssm_lib.shape.align`), as the stage's dataset."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.io.canonical import canonical_json
from ssm_lib.shape.align import generalized_procrustes


def align_dataset(
    ds: xr.Dataset,
    tol: float = 1e-5,
    max_iter: int = 100,
    random_state=0,
    features: Sequence[str] = ("x", "y", "z"),
) -> xr.Dataset:
    """Align a remeshed cohort Dataset (``shape(sample, vertex, feature)``, see
    :func:`ssm_lib.geometry.remesh.remeshed_dataset`).

    Returns a copy with ``shape`` aligned (the coordinate features rotated and translated, the
    others unchanged), ``rotation(sample, row, column)``, ``translation(sample, xyz)`` (mm) with
    ``aligned = original @ rotation + translation`` per sample, and attrs ``gpa_reference``
    (sample id), ``gpa_n_iter``, ``gpa_converged``, ``gpa_tol`` and ``gpa_distances`` (JSON).
    """
    feats = [str(f) for f in ds["feature"].values]
    missing = [f for f in features if f not in feats]
    if missing:
        raise ValueError(f"the dataset has no features {missing} (it has {feats})")
    idx = [feats.index(f) for f in features]
    shape = np.asarray(ds["shape"].transpose("sample", "vertex", "feature").values, np.float64)
    # x, y, z as a view when they are consecutive features (no copy of the cohort); the GPA
    # itself keeps one sample at a time, and the aligned shapes are written into the one
    # output array, sample by sample: the cohort is held twice (input and output), not five times.
    consecutive = idx == list(range(idx[0], idx[0] + len(idx)))
    xyz = shape[..., idx[0] : idx[0] + len(idx)] if consecutive else shape[..., idx]
    res = generalized_procrustes(
        xyz, tol=tol, max_iter=max_iter, random_state=random_state, return_aligned=False
    )
    centroid = xyz.mean(axis=1)
    out_shape = shape.copy()
    for i in range(len(out_shape)):
        out_shape[i][:, idx] = (xyz[i] - centroid[i]) @ res.rotations[i]
    out = ds.copy()
    out["shape"] = (("sample", "vertex", "feature"), out_shape, dict(ds["shape"].attrs))
    out = out.assign_coords(xyz=("xyz", np.array(features, dtype=object)))
    out["rotation"] = (
        ("sample", "row", "column"),
        res.rotations,
        {
            "long_name": "rotation of each sample onto the mean (row vectors: "
            "aligned = original @ rotation + translation)",
            "units": "1",
        },
    )
    out["translation"] = (
        ("sample", "xyz"),
        res.translations,
        {"long_name": "translation applied after the rotation", "units": "mm"},
    )
    ids = [str(s) for s in ds["sample"].values]
    out.attrs.update(
        {
            "gpa_reference": ids[res.reference],
            "gpa_n_iter": int(res.n_iter),
            "gpa_converged": int(res.converged),
            "gpa_tol": float(tol),
            "gpa_distances": canonical_json([float(d) for d in res.distances]),
        }
    )
    return out


def align_vessels(vessels: xr.Dataset, aligned: xr.Dataset) -> xr.Dataset:
    """The head vessels of stage 05 moved with their parents' GPA rotation and translation
    (``aligned = original @ rotation + translation``, per sample): the samples of ``aligned``
    that have vessels, with ``points``, ``ostium_center`` and ``ostium_normal`` (rotated only)
    transformed; radii, lengths and angles unchanged."""
    ids = [str(s) for s in aligned["sample"].values]
    have = [s for s in map(str, vessels["sample"].values) if s in ids]
    v = vessels.sel(sample=have).copy(deep=True)
    rot = aligned["rotation"].sel(sample=have).transpose("sample", "row", "column").values
    tr = aligned["translation"].sel(sample=have).values
    pts = v["points"].transpose("sample", "branch", "point", "xyz").values
    v["points"].values = np.einsum("sbpi,sij->sbpj", pts, rot) + tr[:, None, None, :]
    c = v["ostium_center"].transpose("sample", "branch", "xyz").values
    v["ostium_center"].values = np.einsum("sbi,sij->sbj", c, rot) + tr[:, None, :]
    n = v["ostium_normal"].transpose("sample", "branch", "xyz").values
    v["ostium_normal"].values = np.einsum("sbi,sij->sbj", n, rot)
    v.attrs["title"] = "head vessels moved with their parents' alignment (stage 08)"
    return v
