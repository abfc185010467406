"""Stage 08, align: generalized Procrustes over the remeshed cohort (:mod:`ssm_lib.shape.align`), as the stage's dataset."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.io.canonical import canonical_json
from ssm_lib.shape.align import generalized_procrustes


class _Rows:
    """The ``features`` (columns ``idx``) of a cohort's ``shape(sample, vertex, feature)``, one
    sample at a time: ``rows[i]`` reads sample ``i`` alone (from the file, when the dataset was
    opened lazily)."""

    def __init__(self, shape: xr.DataArray, idx: Sequence[int]):
        self.shape = shape
        self.idx = list(idx)

    def __len__(self) -> int:
        return int(self.shape.sizes["sample"])

    def sample(self, i: int) -> np.ndarray:
        """Sample ``i``'s every feature, (n_vertex, n_feature): a copy of its own."""
        one = self.shape.isel(sample=i).transpose("vertex", "feature")
        return np.array(one.values, dtype=np.float64)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.sample(i)[:, self.idx]


def align_dataset(
    ds: xr.Dataset,
    tol: float = 1e-5,
    max_iter: int = 100,
    random_state=0,
    features: Sequence[str] = ("x", "y", "z"),
) -> xr.Dataset:
    """Align a remeshed cohort Dataset (``shape(sample, vertex, feature)``, see
    :func:`ssm_lib.pipeline.steps.remesh.remeshed_dataset`).

    The cohort is read one sample at a time, once per GPA iteration: ``ds`` opened lazily
    (:meth:`StageContext.open`) is never held whole. Returns a dataset with ``shape`` aligned
    (the coordinate features rotated and translated, the others unchanged) as a lazy dask array
    of one chunk per sample, each read from ``ds`` and moved when it is written or loaded (keep
    ``ds`` open until then); ``rotation(sample, row, column)``, ``translation(sample, xyz)``
    (mm) with ``aligned = original @ rotation + translation`` per sample, and attrs
    ``gpa_reference`` (sample id), ``gpa_n_iter``, ``gpa_converged``, ``gpa_tol`` and
    ``gpa_distances`` (JSON).
    """
    import uuid

    import dask.array as da

    feats = [str(f) for f in ds["feature"].values]
    missing = [f for f in features if f not in feats]
    if missing:
        raise ValueError(f"the dataset has no features {missing} (it has {feats})")
    idx = [feats.index(f) for f in features]
    rows = _Rows(ds["shape"], idx)
    res = generalized_procrustes(
        rows, tol=tol, max_iter=max_iter, random_state=random_state, return_aligned=False
    )
    n, n_vertex = len(rows), int(ds.sizes["vertex"])

    def aligned_block(block_info=None):
        i = block_info[None]["chunk-location"][0]
        one = rows.sample(i)
        xyz = one[:, idx]
        one[:, idx] = (xyz - xyz.mean(axis=0)) @ res.rotations[i]
        return one[None]

    shape = da.map_blocks(
        aligned_block,
        chunks=((1,) * n, (n_vertex,), (len(feats),)),
        dtype=np.float64,
        meta=np.empty((0, 0, 0)),
        name=f"aligned-{uuid.uuid4().hex}",  # not a hash of the (lazy) input
    )
    out = ds.drop_vars("shape").load()
    out["shape"] = (("sample", "vertex", "feature"), shape, dict(ds["shape"].attrs))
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
