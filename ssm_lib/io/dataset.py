"""Meshes, ostium loops and dense shape arrays <-> labelled xarray Datasets (pure, no file I/O).

Per-sample meshes with different vertex counts are stored as CF contiguous ragged arrays
(``points(point, xyz)``, ``faces(face, corner)``, ``point_count(sample)``, ``face_count(sample)``);
callers get ``dict[sample_id, pyvista.PolyData]`` back and never handle offsets. Remeshed cohorts
are dense: ``shape(sample, vertex, feature)``. Units are mm throughout.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import xarray as xr

from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.mesh import faces_array
from ssm_lib.geometry.ostium import OstiumLoop
from ssm_lib.io.canonical import canonical_json

__all__ = [
    "KNOWN_FIELDS",
    "OstiumLoop",
    "Dense",
    "meshes_to_dataset",
    "dataset_to_meshes",
    "ostium_loops_to_dataset",
    "dataset_to_ostium_loops",
    "dense_to_dataset",
    "dataset_to_dense",
    "set_provenance",
    "get_provenance",
]

#: long_name and units of the point/cell fields the pipeline knows; other fields get none.
KNOWN_FIELDS: dict[str, dict[str, str]] = {
    "xi": {
        "long_name": "circumferential coordinate of the (xi, eta) parameterization",
        "units": "1",
    },
    "eta": {"long_name": "axial coordinate of the (xi, eta) parameterization", "units": "1"},
    "gdf": {"long_name": "geodesic distance to the nearest ostium boundary", "units": "mm"},
    "gsdf": {
        "long_name": "geodesic signed distance to the ostium boundaries (negative inside)",
        "units": "mm",
    },
    "membership": {"long_name": "branch membership label", "units": "1"},
    "Normals": {"long_name": "unit surface normal", "units": "1"},
}

_RESERVED = {
    "points",
    "faces",
    "point_count",
    "face_count",
    "sample",
    "xyz",
    "corner",
    "loop_vertex",
    "loop_count",
    "loop_sample",
    "loop_branch",
    "loop_points",
}
_FIELD_DATA_ATTR = "field_data"
_XYZ = np.array(["x", "y", "z"])


# --------------------------------------------------------------------------- ragged meshes
def _check_triangles(sid: str, mesh) -> np.ndarray:
    """Return faces of shape (n_face, 3) or raise naming the sample."""
    other = {"vertex": mesh.n_verts, "line": mesh.n_lines, "strip": mesh.n_strips}
    bad = ", ".join(f"{v} {k}" for k, v in other.items() if v)
    if bad:
        raise ValueError(
            f"sample {sid!r}: mesh has non-triangle cells ({bad}); "
            "only triangle surfaces are stored: triangulate it first (mesh.triangulate()) "
            "or remove the extra cells"
        )
    if np.asarray(mesh.faces).size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if not mesh.is_all_triangles:
        sizes = np.unique(_face_sizes(mesh.faces))
        raise ValueError(
            f"sample {sid!r}: mesh has non-triangle faces (polygons with {sizes.tolist()} "
            "corners); "
            "only triangle surfaces are stored: triangulate it first (mesh.triangulate())"
        )
    return faces_array(mesh)


def _face_sizes(flat: np.ndarray) -> np.ndarray:
    sizes, i = [], 0
    while i < len(flat):
        sizes.append(int(flat[i]))
        i += int(flat[i]) + 1
    return np.asarray(sizes)


def _field_attrs(name: str) -> dict[str, str]:
    return dict(KNOWN_FIELDS.get(name, {}))


def _collect_fields(meshes: Mapping[str, Any], kind: str) -> dict[str, tuple[np.dtype, tuple]]:
    """Field name -> (dtype, trailing shape), checking every mesh has the same fields."""
    ids = list(meshes)
    per_sample = {sid: getattr(meshes[sid], kind) for sid in ids}
    names: dict[str, str] = {}  # field -> first sample that has it
    for sid in ids:
        for name in per_sample[sid].keys():
            names.setdefault(name, sid)
    label = "point" if kind == "point_data" else "cell"
    out: dict[str, tuple[np.dtype, tuple]] = {}
    for name, owner in names.items():
        if name in _RESERVED:
            raise ValueError(
                f"sample {owner!r}: {label} field {name!r} clashes with a reserved "
                f"variable name; rename it"
            )
        ref = np.asarray(per_sample[owner][name])
        for sid in ids:
            if name not in per_sample[sid].keys():
                raise ValueError(
                    f"{label} field {name!r} is present in sample {owner!r} but missing in sample "
                    f"{sid!r}; every mesh must carry the same fields (add it or remove it "
                    "everywhere)"
                )
            arr = np.asarray(per_sample[sid][name])
            if arr.shape[1:] != ref.shape[1:]:
                raise ValueError(
                    f"{label} field {name!r} has per-item shape {ref.shape[1:]} in sample "
                    f"{owner!r} "
                    f"but {arr.shape[1:]} in sample {sid!r}"
                )
            if arr.dtype.kind in "OUS":
                raise ValueError(
                    f"sample {sid!r}: {label} field {name!r} holds strings; only "
                    "numeric and boolean fields can be stored"
                )
        dtype = np.result_type(*[np.asarray(per_sample[s][name]).dtype for s in ids])
        if ref.ndim > 2:
            raise ValueError(
                f"sample {owner!r}: {label} field {name!r} has {ref.ndim} dimensions; "
                "at most (n, n_component) is supported"
            )
        out[name] = (dtype, ref.shape[1:])
    return out


def _field_data_json(sid: str, mesh) -> dict[str, Any]:
    out = {}
    for name in mesh.field_data.keys():
        val = mesh.field_data[name]
        arr = np.asarray(val)
        if arr.dtype.kind in "US" or isinstance(val, str):
            out[name] = {"dtype": "str", "shape": list(arr.shape), "values": arr.tolist()}
        elif arr.dtype.kind in "biuf":
            out[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "values": arr.tolist()}
        else:
            raise ValueError(
                f"sample {sid!r}: field_data {name!r} of dtype {arr.dtype} cannot be "
                "stored; use strings or numbers"
            )
    return out


def meshes_to_dataset(
    meshes: Mapping[str, Any], *, attrs: Mapping[str, Any] | None = None
) -> xr.Dataset:
    """Store per-sample triangle meshes as CF contiguous ragged arrays.

    Parameters
    ----------
    meshes : dict of sample id -> pyvista.PolyData
        Triangle surfaces in mm; iteration order becomes the ``sample`` order.
    attrs : dict, optional
        Dataset attributes; values that are not str/number are stored as canonical JSON strings.

    Returns
    -------
    xarray.Dataset
        ``points(point, xyz)`` float64 mm, ``faces(face, corner)`` int32 with indices within the
        sample, ``point_count(sample)``, ``face_count(sample)`` (CF ``sample_dimension``), every
        point field on ``point`` (``(point, <name>_component)`` if multi-component), every cell
        field on ``face``, and field_data as the JSON attr ``field_data`` ({sample: {name: ...}}).

    Raises
    ------
    ValueError
        If a mesh has non-triangle cells, or a field is present in one mesh but not another
        (both samples are named).
    """
    if not isinstance(meshes, Mapping):
        raise TypeError("meshes must be a dict {sample_id: pyvista.PolyData}")
    ids = [str(s) for s in meshes]
    if len(set(ids)) != len(ids):
        raise ValueError("sample ids are not unique after conversion to str")
    meshes = {str(k): v for k, v in meshes.items()}
    faces_per, points_per = {}, {}
    for sid in ids:
        m = meshes[sid]
        faces_per[sid] = _check_triangles(sid, m)
        points_per[sid] = np.asarray(m.points, dtype=np.float64).reshape(-1, 3)
    pfields = _collect_fields(meshes, "point_data")
    cfields = _collect_fields(meshes, "cell_data")
    clash = set(pfields) & set(cfields)
    if clash:
        raise ValueError(
            f"fields {sorted(clash)} are both point and cell fields; rename one of them"
        )

    point_count = np.array([len(points_per[s]) for s in ids], dtype=np.int64)
    face_count = np.array([len(faces_per[s]) for s in ids], dtype=np.int64)
    if point_count.max(initial=0) > np.iinfo(np.int32).max:
        raise ValueError("a mesh has more than 2**31 points; not supported")
    points = (
        np.concatenate([points_per[s] for s in ids]) if ids else np.zeros((0, 3), dtype=np.float64)
    )
    faces = (
        np.concatenate([faces_per[s] for s in ids]).astype(np.int32)
        if ids
        else np.zeros((0, 3), dtype=np.int32)
    )

    data_vars: dict[str, Any] = {
        "points": (("point", "xyz"), points, {"long_name": "vertex coordinates", "units": "mm"}),
        "faces": (
            ("face", "corner"),
            faces,
            {"long_name": "triangle vertex indices within the sample (0-based)", "units": "1"},
        ),
        "point_count": (
            ("sample",),
            point_count,
            {"long_name": "number of points of each sample", "sample_dimension": "point"},
        ),
        "face_count": (
            ("sample",),
            face_count,
            {"long_name": "number of faces of each sample", "sample_dimension": "face"},
        ),
    }
    for kind, fields, dim, _counts in (
        ("point_data", pfields, "point", point_count),
        ("cell_data", cfields, "face", face_count),
    ):
        for name, (dtype, trailing) in fields.items():
            parts = [
                np.asarray(getattr(meshes[s], kind)[name]).astype(dtype, copy=False) for s in ids
            ]
            arr = np.concatenate(parts) if parts else np.zeros((0, *trailing), dtype=dtype)
            dims = (dim,) if not trailing else (dim, f"{name}_component")
            data_vars[name] = (dims, arr, _field_attrs(name))

    fd = {s: _field_data_json(s, meshes[s]) for s in ids}
    ds_attrs = _encode_attrs(attrs)
    if any(fd.values()):
        ds_attrs[_FIELD_DATA_ATTR] = canonical_json(fd)
    return xr.Dataset(
        data_vars,
        coords={
            "sample": ("sample", np.array(ids, dtype=object), {"long_name": "sample id"}),
            "xyz": ("xyz", _XYZ),
        },
        attrs=ds_attrs,
    )


def _encode_attrs(attrs: Mapping[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in (attrs or {}).items():
        if isinstance(v, (str, int, float, np.integer, np.floating)) and not isinstance(v, bool):
            out[k] = v
        else:
            out[k] = canonical_json(v)
    return out


def _offsets(counts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])


def dataset_to_meshes(ds: xr.Dataset, samples: Iterable[str] | None = None) -> dict[str, Any]:
    """Rebuild ``{sample_id: pyvista.PolyData}`` from a ragged mesh Dataset.

    Parameters
    ----------
    ds : xarray.Dataset
        As made by :func:`meshes_to_dataset` (possibly merged with other variables).
    samples : iterable of str, optional
        Only these samples (default: all, in dataset order).

    Returns
    -------
    dict of str -> pyvista.PolyData
        Points (mm, float64), triangles, point fields (variables whose first dim is ``point``),
        cell fields (first dim ``face``) and field_data from the ``field_data`` attr.
    """
    import pyvista as pv

    for v in ("points", "faces", "point_count", "face_count"):
        if v not in ds:
            raise ValueError(
                f"dataset has no {v!r} variable: it is not a ragged mesh dataset "
                "(made by ssm_lib.io.dataset.meshes_to_dataset)"
            )
    ids = [str(s) for s in ds["sample"].values]
    pc = ds["point_count"].values.astype(np.int64)
    fc = ds["face_count"].values.astype(np.int64)
    if pc.sum() != ds.sizes["point"] or fc.sum() != ds.sizes["face"]:
        raise ValueError(
            f"ragged counts do not add up: sum(point_count)={pc.sum()} vs {ds.sizes['point']} "
            f"points, sum(face_count)={fc.sum()} vs {ds.sizes['face']} faces; the dataset is "
            "corrupt or was subset along point/face without updating the counts"
        )
    po, fo = _offsets(pc), _offsets(fc)
    points = ds["points"].transpose("point", "xyz").values
    faces = ds["faces"].transpose("face", "corner").values
    pnames = [
        n for n, v in ds.data_vars.items() if n not in _RESERVED and v.dims and v.dims[0] == "point"
    ]
    cnames = [
        n for n, v in ds.data_vars.items() if n not in _RESERVED and v.dims and v.dims[0] == "face"
    ]
    pvals = {n: ds[n].values for n in pnames}
    cvals = {n: ds[n].values for n in cnames}
    fd = json.loads(ds.attrs[_FIELD_DATA_ATTR]) if _FIELD_DATA_ATTR in ds.attrs else {}

    wanted = ids if samples is None else [str(s) for s in samples]
    index = {s: i for i, s in enumerate(ids)}
    out: dict[str, Any] = {}
    for sid in wanted:
        if sid not in index:
            raise KeyError(f"sample {sid!r} is not in the dataset (it has {len(ids)} samples)")
        i = index[sid]
        pts = np.ascontiguousarray(points[po[i] : po[i + 1]], dtype=np.float64)
        tri = faces[fo[i] : fo[i + 1]].astype(np.int64)
        if tri.size and (tri.min() < 0 or tri.max() >= len(pts)):
            raise ValueError(f"sample {sid!r}: face indices out of range [0, {len(pts)})")
        if len(tri):
            mesh = pv.PolyData.from_regular_faces(pts, tri)
        else:  # pv.PolyData(pts) would add one vertex cell per point
            mesh = pv.PolyData()
            if len(pts):
                mesh.points = pts
        for n in pnames:
            mesh.point_data[n] = pvals[n][po[i] : po[i + 1]]
        for n in cnames:
            mesh.cell_data[n] = cvals[n][fo[i] : fo[i + 1]]
        for name, spec in fd.get(sid, {}).items():
            if spec["dtype"] == "str":
                val = spec["values"]
                mesh.field_data[name] = val if isinstance(val, str) else np.array(val, dtype=str)
            else:
                mesh.field_data[name] = np.array(spec["values"], dtype=spec["dtype"]).reshape(
                    spec["shape"]
                )
        out[sid] = mesh
    return out


# --------------------------------------------------------------------------- ostium loops
def ostium_loops_to_dataset(loops: Iterable[OstiumLoop | Sequence[Any]]) -> xr.Dataset:
    """Store ostium loops as CF contiguous ragged arrays.

    Parameters
    ----------
    loops : iterable of OstiumLoop or (sample, branch, vertices[, points]) tuples

    Returns
    -------
    xarray.Dataset
        ``loop_vertex(loop_point)`` int32, ``loop_count(loop)`` (CF sample_dimension
        ``loop_point``), ``loop_sample(loop)`` and ``loop_branch(loop)`` strings, and
        ``loop_points(loop_point, xyz)`` mm if every loop has points. Its dims do not clash with a
        mesh dataset, so ``xr.merge([meshes_ds, loops_ds])`` works.
    """
    items = [OstiumLoop(*lp) for lp in loops]
    with_points = [lp.points is not None for lp in items]
    if any(with_points) and not all(with_points):
        raise ValueError(
            "some ostium loops have points and others do not; give points for all loops or for none"
        )
    verts = []
    for lp in items:
        v = np.asarray(lp.vertices)
        if v.ndim != 1 or (v.size and v.dtype.kind not in "iu"):
            raise ValueError(
                f"sample {lp.sample!r}, branch {lp.branch!r}: loop vertices must be "
                f"a 1-D integer array, got shape {v.shape} dtype {v.dtype}"
            )
        verts.append(v.astype(np.int32))
    data_vars: dict[str, Any] = {
        "loop_vertex": (
            ("loop_point",),
            np.concatenate(verts) if verts else np.zeros(0, np.int32),
            {
                "long_name": "ostium loop vertex index within the sample's mesh (0-based)",
                "units": "1",
            },
        ),
        "loop_count": (
            ("loop",),
            np.array([len(v) for v in verts], dtype=np.int64),
            {
                "long_name": "number of vertices of each ostium loop",
                "sample_dimension": "loop_point",
            },
        ),
        "loop_sample": (
            ("loop",),
            np.array([str(lp.sample) for lp in items], dtype=object),
            {"long_name": "sample id of each ostium loop"},
        ),
        "loop_branch": (
            ("loop",),
            np.array([str(lp.branch) for lp in items], dtype=object),
            {"long_name": "branch name of each ostium loop"},
        ),
    }
    if items and all(with_points):
        pts = []
        for lp, v in zip(items, verts):
            p = np.asarray(lp.points, dtype=np.float64)
            if p.shape != (len(v), 3):
                raise ValueError(
                    f"sample {lp.sample!r}, branch {lp.branch!r}: loop points have "
                    f"shape {p.shape}, expected ({len(v)}, 3)"
                )
            pts.append(p)
        data_vars["loop_points"] = (
            ("loop_point", "xyz"),
            np.concatenate(pts),
            {"long_name": "ostium loop vertex coordinates", "units": "mm"},
        )
    return xr.Dataset(data_vars, coords={"xyz": ("xyz", _XYZ)})


def dataset_to_ostium_loops(ds: xr.Dataset) -> list[OstiumLoop]:
    """Inverse of :func:`ostium_loops_to_dataset`: the loops in stored order."""
    for v in ("loop_vertex", "loop_count", "loop_sample", "loop_branch"):
        if v not in ds:
            raise ValueError(f"dataset has no {v!r} variable: it holds no ostium loops")
    counts = ds["loop_count"].values.astype(np.int64)
    if counts.sum() != ds.sizes["loop_point"]:
        raise ValueError(
            f"sum(loop_count)={counts.sum()} differs from {ds.sizes['loop_point']} "
            "loop points; the dataset is corrupt"
        )
    off = _offsets(counts)
    verts = ds["loop_vertex"].values
    pts = ds["loop_points"].transpose("loop_point", "xyz").values if "loop_points" in ds else None
    return [
        OstiumLoop(
            str(s),
            str(b),
            verts[off[i] : off[i + 1]].astype(np.int64),
            None if pts is None else pts[off[i] : off[i + 1]].copy(),
        )
        for i, (s, b) in enumerate(zip(ds["loop_sample"].values, ds["loop_branch"].values))
    ]


# --------------------------------------------------------------------------- dense shapes
class Dense(NamedTuple):
    """Dense cohort: ``shape`` ndarray of shape (n_sample, n_vertex, n_feature) (a DataArray
    read lazily from :func:`dataset_to_dense` with ``lazy=True``)."""

    shape: np.ndarray
    sample_ids: list[str]
    features: list[str]
    coords: dict[str, np.ndarray]
    grid_faces: np.ndarray | None
    attrs: dict[str, Any]


def dense_to_dataset(
    shape: np.ndarray,
    sample_ids: Sequence[str],
    features: Sequence[str] = ("x", "y", "z", "gsdf"),
    coords: Mapping[str, Any] | None = None,
    grid_faces: np.ndarray | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> xr.Dataset:
    """Dense per-vertex features of a remeshed cohort as ``shape(sample, vertex, feature)``.

    Parameters
    ----------
    shape : ndarray of shape (n_sample, n_vertex, n_feature)
        x, y, z in mm; gsdf in mm (a dask array is kept as it is, not computed).
    sample_ids : sequence of str, length n_sample
    features : sequence of str, length n_feature
    coords : dict, optional
        Per-vertex coordinates such as ``{"xi": (n_vertex,), "eta": (n_vertex,)}``; a value may
        also be an xarray ``(dims, values[, attrs])`` tuple.
    grid_faces : int ndarray of shape (n_face, 3), optional
        The grid's triangulation (indices into ``vertex``), stored as ``grid_faces(face, corner)``.
    attrs : dict, optional
        e.g. grid sizes ``{"n_xi": 100, "n_eta": 100}``; non-scalars become JSON strings.
    """
    if getattr(shape, "__dask_graph__", None) is None:  # a dask array stays lazy
        shape = np.asarray(shape)
    if shape.ndim != 3:
        raise ValueError(
            f"shape must have shape (n_sample, n_vertex, n_feature), got {shape.shape}"
        )
    ids = [str(s) for s in sample_ids]
    feats = [str(f) for f in features]
    if len(ids) != shape.shape[0] or len(feats) != shape.shape[2]:
        raise ValueError(
            f"shape {shape.shape} does not match {len(ids)} sample ids and "
            f"{len(feats)} features {feats}"
        )
    xcoords: dict[str, Any] = {
        "sample": ("sample", np.array(ids, dtype=object), {"long_name": "sample id"}),
        "feature": ("feature", np.array(feats, dtype=object)),
    }
    for name, val in (coords or {}).items():
        if isinstance(val, tuple):
            xcoords[name] = val
        else:
            arr = np.asarray(val)
            if arr.shape[:1] != (shape.shape[1],):
                raise ValueError(
                    f"coord {name!r} has shape {arr.shape}; expected "
                    f"({shape.shape[1]},) (one value per vertex)"
                )
            xcoords[name] = (
                ("vertex",) + tuple(f"{name}_component" for _ in arr.shape[1:]),
                arr,
                _field_attrs(name),
            )
    data_vars: dict[str, Any] = {
        "shape": (
            ("sample", "vertex", "feature"),
            shape,
            {
                "long_name": "per-vertex features of each sample (x, y, z and gsdf in mm)",
                "units": "mm",
            },
        ),
    }
    if grid_faces is not None:
        gf = np.asarray(grid_faces)
        if gf.ndim != 2 or gf.shape[1] != 3:
            raise ValueError(f"grid_faces must have shape (n_face, 3), got {gf.shape}")
        if gf.size and (gf.min() < 0 or gf.max() >= shape.shape[1]):
            raise ValueError(f"grid_faces indices out of range [0, {shape.shape[1]})")
        data_vars["grid_faces"] = (
            ("face", "corner"),
            gf.astype(np.int32),
            {
                "long_name": "triangulation of the common grid (0-based vertex indices)",
                "units": "1",
            },
        )
    return xr.Dataset(data_vars, coords=xcoords, attrs=_encode_attrs(attrs))


def dataset_to_dense(ds: xr.Dataset, lazy: bool = False) -> Dense:
    """Inverse of :func:`dense_to_dataset`. ``lazy``: ``shape`` stays the (sample, vertex,
    feature) DataArray, read only where it is indexed (of a lazily opened dataset: one sample
    read at a time as ``shape[i]``), not loaded as an ndarray."""
    if "shape" not in ds:
        raise ValueError("dataset has no 'shape' variable: it is not a dense (remeshed) dataset")
    da = ds["shape"].transpose("sample", "vertex", "feature")
    coords = {
        n: c.values
        for n, c in ds.coords.items()
        if n not in ("sample", "feature") and c.dims and c.dims[0] == "vertex"
    }
    gf = ds["grid_faces"].values.astype(np.int64) if "grid_faces" in ds else None
    return Dense(
        da if lazy else da.values,
        [str(s) for s in ds["sample"].values],
        [str(f) for f in ds["feature"].values],
        coords,
        gf,
        dict(ds.attrs),
    )


# --------------------------------------------------------------------------- provenance
def set_provenance(ds: xr.Dataset, key: str, obj: Any) -> xr.Dataset:
    """Store ``obj`` as canonical JSON (sorted keys, no whitespace) in ``ds.attrs[key]``.

    Modifies ``ds.attrs`` in place and returns ``ds`` for chaining.
    """
    ds.attrs[key] = canonical_json(obj)
    return ds


def get_provenance(ds: xr.Dataset, key: str, default: Any = None) -> Any:
    """Decode the JSON string ``ds.attrs[key]`` (``default`` if absent)."""
    if key not in ds.attrs:
        return default
    try:
        return json.loads(ds.attrs[key])
    except (TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"attribute {key!r} is not a JSON string: {e}") from None


def centerlines_to_dataset(centerlines: dict):
    """``{sample: Centerline}`` as CF ragged arrays: ``cl_points(cl_point, xyz)`` mm,
    ``cl_radius(cl_point)`` mm, ``cl_abscissa(cl_point)`` mm, ``cl_count(sample)``."""
    import xarray as xr

    cls = list(centerlines.values())
    return xr.Dataset(
        {
            "cl_points": (
                ("cl_point", "xyz"),
                np.vstack([c.points for c in cls] + [np.zeros((0, 3))]),
                {"units": "mm", "long_name": "centerline points, root to outlet"},
            ),
            "cl_radius": (
                "cl_point",
                np.concatenate([c.radius for c in cls] + [np.zeros(0)]),
                {"units": "mm", "long_name": "radius of the maximal inscribed sphere"},
            ),
            "cl_abscissa": (
                "cl_point",
                np.concatenate([c.abscissa for c in cls] + [np.zeros(0)]),
                {"units": "mm", "long_name": "arc length from the root"},
            ),
            "cl_count": (
                "sample",
                np.array([len(c.points) for c in cls], dtype=np.int64),
                {"sample_dimension": "cl_point"},
            ),
        },
        coords={"sample": np.array(list(centerlines), dtype=object), "xyz": ["x", "y", "z"]},
    )


def dataset_to_centerlines(ds) -> dict:
    """Inverse of :func:`centerlines_to_dataset`."""
    off = np.concatenate([[0], np.cumsum(ds["cl_count"].values)])
    p, r, s = ds["cl_points"].values, ds["cl_radius"].values, ds["cl_abscissa"].values
    return {
        str(sid): Centerline(p[off[i] : off[i + 1]], r[off[i] : off[i + 1]], s[off[i] : off[i + 1]])
        for i, sid in enumerate(ds["sample"].values)
    }


# --------------------------------------------------------------------------- head vessels
def branch_centerlines_to_dataset(rows: Iterable[tuple[str, str, Centerline]]) -> xr.Dataset:
    """Arch-branch centerlines as CF ragged arrays, one row per (sample, branch, vessel end):
    ``bcl_points(bcl_point, xyz)`` mm, ``bcl_radius(bcl_point)`` mm, ``bcl_count(path)`` (CF
    sample_dimension ``bcl_point``), ``bcl_sample(path)``, ``bcl_branch(path)``. Each path runs
    as stage 01 refines it: from the vessel's end inward to where it leaves the parent."""
    rows = list(rows)
    cls = [c for _, _, c in rows]
    return xr.Dataset(
        {
            "bcl_points": (
                ("bcl_point", "xyz"),
                np.vstack([c.points for c in cls] + [np.zeros((0, 3))]),
                {"units": "mm", "long_name": "branch centerline points, vessel end to parent"},
            ),
            "bcl_radius": (
                "bcl_point",
                np.concatenate([c.radius for c in cls] + [np.zeros(0)]),
                {"units": "mm", "long_name": "radius of the maximal inscribed sphere (capped)"},
            ),
            "bcl_count": (
                "path",
                np.array([len(c.points) for c in cls], dtype=np.int64),
                {"sample_dimension": "bcl_point", "long_name": "points of each path"},
            ),
            "bcl_sample": ("path", np.array([s for s, _, _ in rows], dtype=object)),
            "bcl_branch": ("path", np.array([b for _, b, _ in rows], dtype=object)),
        },
        coords={"xyz": ("xyz", _XYZ)},
    )


def dataset_to_branch_centerlines(ds: xr.Dataset) -> dict[str, dict[str, list[Centerline]]]:
    """Inverse of :func:`branch_centerlines_to_dataset`: ``{sample: {branch: [Centerline]}}``."""
    counts = ds["bcl_count"].values.astype(np.int64)
    if counts.sum() != ds.sizes["bcl_point"]:
        raise ValueError(
            f"sum(bcl_count)={counts.sum()} differs from {ds.sizes['bcl_point']} "
            "branch centerline points; the dataset is corrupt"
        )
    off = _offsets(counts)
    p, r = ds["bcl_points"].transpose("bcl_point", "xyz").values, ds["bcl_radius"].values
    out: dict[str, dict[str, list[Centerline]]] = {}
    for i, (s, b) in enumerate(zip(ds["bcl_sample"].values, ds["bcl_branch"].values)):
        pts = p[off[i] : off[i + 1]].copy()
        out.setdefault(str(s), {}).setdefault(str(b), []).append(
            Centerline(pts, r[off[i] : off[i + 1]].copy(), arc_length(pts))
        )
    return out


# --------------------------------------------------------------------------- models
def parent_rows(model_ds: xr.Dataset) -> xr.Dataset:
    """A stage 09 model dataset cut to its parent grid's rows (what the figures, the explorer
    and the parent-only surfaces draw); the dataset itself when it has no vessel rows."""
    if "row_block" not in model_ds.coords:
        return model_ds
    n = int((model_ds["row_block"].values == "parent").sum())
    return model_ds.isel(vertex=slice(0, n))
