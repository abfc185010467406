"""Per-sample results ("parts") of the per-sample stages, stored once and shared by entries.

Stages 00-06 work on each sample alone. Each sample's result there is a *part*: the stage's
datasets restricted to that one sample, kept in the registry's part store::

    <root>/samples/<stage>/<key>/<name>.nc   one netCDF file per dataset, for one sample
    <root>/samples/<stage>/<key>/part.json   {stage, key, sample, files: {name.nc: sha256, size}}

A part's **key** is the hash of what the sample's result depends on, and nothing else
(:func:`sample_key`): the stage, its parameters and code (the *salt*, :func:`stage_salt`), the
sample id, and the keys of the same sample's parts in the stage's inputs (for stage 00, the hash
of the sample's own file, or of its generator parameters). Keys therefore chain like a Merkle
tree, and a sample's key in every stage is known before anything runs: adding one mesh to a
cohort adds one new key per stage, and every other sample's parts are reused.

A per-sample stage's registry entry holds no copy of its samples' data: its ``parts.json``
lists, in sample order, each sample's part key and the sha256 of its ``part.json``, so the
entry, the part index and the part files are checked as one chain on every read
(:meth:`PartStore.read`). :func:`concat_parts` assembles the cohort's dataset from the parts,
and :meth:`ssm_lib.pipeline.registry.Entry.open_dataset` does it for readers, who see the same
dataset a whole-cohort write would have given (``tests/test_parts.py``).

Why one netCDF file per (sample, dataset), not one zarr store or netCDF groups: a worker writes
its sample's files with no lock and no shared file; a part is complete when its folder is
renamed into place (atomic on one file system, also on a shared one); and reading one sample
opens only its own small files, which netCDF4 does in about a millisecond each
(``benchmarks/bench_scale.py`` measures reads and sizes).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ssm_lib.io.canonical import canonical_json

__all__ = [
    "PARTS_FILE",
    "PART_META",
    "STORE",
    "CorruptPartError",
    "PartStore",
    "concat_parts",
    "sample_key",
    "stage_salt",
]

STORE = "samples"  # the part store's folder in the registry root
PARTS_FILE = "parts.json"  # a per-sample stage entry's index of its parts
PART_META = "part.json"
KEY_LENGTH = 24
#: attribute of a dataset naming the dimensions that are *not* per sample although a variable
#: starts with them (JSON list); every other leading dimension is concatenated over samples
SHARED_DIMS = "shared_dims"


class CorruptPartError(RuntimeError):
    """A stored part does not match its record (a changed, missing or unreadable file)."""


def stage_salt(stage: str, parameters: Mapping[str, Any], code_hash: str) -> str:
    """The part of every sample key that is the stage's own: its name, parameters and code."""
    payload = {"stage": stage, "parameters": dict(parameters), "code_hash": code_hash}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def sample_key(salt: str, sample: str, inputs: Mapping[str, str]) -> str:
    """The key of ``sample``'s part: the stage's salt, the sample id and ``inputs`` ({input
    stage: the sample's key there}; for stage 00, {"source": hash of the sample's input})."""
    payload = {"salt": salt, "sample": str(sample), "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:KEY_LENGTH]


def stage_keys(
    salt: str,
    inputs: Mapping[str, Mapping[str, str]],
    sources: Mapping[str, str] | None = None,
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """{sample: the key of its part} in one stage: stage 00 keys each sample on ``sources``
    ({sample: hash of its input}); the others on its keys in every input stage (``inputs``,
    {input stage: {sample: key}}), over the samples every input has, in the first input's
    order. ``extra``: what the stage took from the whole cohort (a pooled value), in every
    key. Both ``ssm status`` and the stage's notebook key samples with it."""
    extra = dict(extra or {})
    if sources is not None:
        return {s: sample_key(salt, s, {"source": h, **extra}) for s, h in sources.items()}
    first = next(iter(inputs.values()), {})
    return {
        s: sample_key(salt, s, {**{i: k[s] for i, k in inputs.items()}, **extra})
        for s in first
        if all(s in k for k in inputs.values())
    }


# ------------------------------------------------------------------------------------------------
# Assembling a cohort dataset from per-sample datasets


def _per_sample_dims(parts: Sequence) -> set[str]:
    shared = set()
    for p in parts:
        shared |= set(json.loads(p.attrs.get(SHARED_DIMS, "[]")))
    return {
        v.dims[0] for p in parts for v in p.data_vars.values() if v.dims and v.dims[0] not in shared
    }


def _merged_attr(key: str, values: list) -> Any:
    first = values[0]
    if all(_same(v, first) for v in values[1:]):
        return first
    try:
        dicts = [json.loads(v) for v in values]
    except (TypeError, json.JSONDecodeError):
        dicts = None
    keys = [set(d) for d in dicts] if dicts and all(isinstance(d, dict) for d in dicts) else []
    disjoint = keys and sum(map(len, keys)) == len(set().union(*keys))
    if not disjoint:
        raise ValueError(
            f"the samples' datasets disagree on attribute {key!r} ({first!r} against "
            f"{next(v for v in values if not _same(v, first))!r}); a per-sample stage's "
            "attributes must be the same for every sample, or JSON objects keyed by sample "
            "(each sample's own keys)"
        )
    merged: dict = {}
    for d in dicts:
        merged.update(d)
    return canonical_json(merged)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


def _on_common_labels(parts: list, per_sample: set[str]) -> list:
    """The parts reindexed onto one set of labels along each labelled dimension that is not
    per sample but whose labels differ between them (the vessels' ``branch`` slots when one
    sample has an extra arch branch): the longest list of labels, then any other in order of
    appearance; a missing slot is NaN, "" or False."""
    labelled = {d for p in parts for d in p.dims if d not in per_sample and d in p.coords}
    for d in sorted(labelled):
        lists = [[str(x) for x in p[d].values] if d in p.coords else [] for p in parts]
        if all(lab == lists[0] for lab in lists):
            continue
        union = list(dict.fromkeys(x for lab in sorted(lists, key=len, reverse=True) for x in lab))
        out = []
        for p in parts:
            fill = {
                n: (False if v.dtype == bool else "" if v.dtype.kind == "O" else np.nan)
                for n, v in p.data_vars.items()
                if d in v.dims
            }
            out.append(p.reindex({d: np.array(union, dtype=object)}, fill_value=fill))
        parts = out
    return parts


def concat_parts(parts: Iterable, name: str = "data"):
    """The cohort dataset made of per-sample datasets, in the given order.

    Every variable whose first dimension is a per-sample one (``sample``, ``point``, ``face``,
    ``loop``, ``end``..., i.e. any leading dimension not listed in the ``shared_dims``
    attribute) is concatenated along it; any other variable (``xyz``, a parameter table) must
    be the same in every part. Attributes must agree, except JSON objects keyed by sample (the
    notes, a mesh's field data), which are merged. This is the inverse of writing each sample
    alone: ``concat_parts([f({s}) for s in S]) == f(S)`` for the stages' dataset builders.
    """
    import xarray as xr

    parts = list(parts)
    if not parts:
        raise ValueError(f"no part to assemble dataset {name!r} from")
    if len(parts) == 1:
        return parts[0]
    dims = _per_sample_dims(parts)
    parts = _on_common_labels(parts, dims)
    # The variables in the order the parts first have them; a part with nothing along a
    # variable's leading dimension (a sample with no ostium loop) may lack that variable.
    names = list(dict.fromkeys(n for p in parts for n in p.variables))
    owner = {n: next(p for p in parts if n in p.variables) for n in names}
    for n in names:
        v = owner[n].variables[n]
        for p in parts:
            if n not in p.variables and not (
                v.dims and v.dims[0] in dims and not p.sizes.get(v.dims[0], 0)
            ):
                raise ValueError(
                    f"dataset {name!r}: the samples do not all have variable {n!r}; every "
                    "sample must carry the same ones"
                )
    first = parts[0]
    out_vars, out_coords = {}, {}
    for n in names:
        v = owner[n].variables[n]
        if v.dims and v.dims[0] in dims:
            empty = np.zeros((0, *v.shape[1:]), dtype=v.dtype)
            values = np.concatenate(
                [np.asarray(p.variables[n].values) if n in p.variables else empty for p in parts],
                axis=0,
            )
        else:
            values = v.values
            for p in parts[1:]:
                if not _same(p.variables[n].values, values):
                    raise ValueError(
                        f"dataset {name!r}: variable {n!r} (dims {v.dims}) differs between "
                        "samples although it is not per sample"
                    )
        target = out_coords if n in owner[n].coords else out_vars
        target[n] = xr.Variable(v.dims, values, dict(v.attrs), dict(v.encoding))
    keys = list(dict.fromkeys(k for p in parts for k in p.attrs))
    attrs = {
        k: _merged_attr(k, [p.attrs[k] for p in parts if k in p.attrs])
        for k in keys
        if k != SHARED_DIMS
    }
    if SHARED_DIMS in first.attrs:
        attrs[SHARED_DIMS] = first.attrs[SHARED_DIMS]
    return xr.Dataset(out_vars, coords=out_coords, attrs=attrs)


# ------------------------------------------------------------------------------------------------
# The store


#: float64 arrays of at least :data:`ROUNDED_SIZE` values are stored rounded to this many
#: significant bits, float32's precision (a relative error below 2**-24, 0.02 um at 300 mm):
#: netCDF's BitRound quantization zeroes the rest of each mantissa, which zlib then stores in
#: about half the bytes (an aorta's points: 813 kB -> 380 kB). The variable stays float64
#: and says so itself (netCDF writes its ``_QuantizeBitRoundNumberOfSignificantBits``).
#: Rounding is idempotent: a value read back and stored again is stored unchanged. The model
#: (stage 09) is rounded too: its modes are then orthonormal to 4e-9 and rebuild each training
#: shape of the 24-aorta demo within 4e-6 mm (5e-12 mm stored exactly), in 3.3 MB, not 7.2.
ROUNDED_BITS = 23
#: smaller arrays (per-sample scalars, transforms, loops' few points) are stored exactly
ROUNDED_SIZE = 1024
ROUNDED_ATTR = "_QuantizeBitRoundNumberOfSignificantBits"


#: text variables of at least this many characters are stored as compressed characters: a
#: synthetic aorta's ground truth (JSON, 54 kB) in 31 kB
PACKED_TEXT = 4096


def _is_text(var) -> bool:
    """Whether a variable holds strings only."""
    return all(isinstance(x, str) for x in np.asarray(var.values).flat)


def _characters(var) -> int:
    """The characters of a text variable (0 when it holds anything but strings)."""
    return sum(len(x) for x in np.asarray(var.values).flat) if _is_text(var) else 0


def netcdf_encoding(ds, rounded: bool = True) -> dict:
    """zlib on numeric variables (a 24-aorta cohort goes from 47 MB to about half) and long
    text (:data:`PACKED_TEXT`), large
    float64 arrays rounded to :data:`ROUNDED_BITS` significant bits (unless not ``rounded``),
    and a variable over
    samples and more stored in chunks of one sample: a stage that reads a cohort one sample at
    a time (stage 08) then reads and inflates only that sample."""
    encoding = {}
    for v in ds.variables:
        var = ds[v]
        if var.dtype.kind in "UO" and _characters(var) >= PACKED_TEXT:
            # a netCDF string of variable length cannot be compressed; as characters it can
            encoding[v] = {"dtype": "S1", "zlib": True, "complevel": 4}
            continue
        if var.dtype.kind not in "biuf":
            continue
        encoding[v] = {"zlib": True, "complevel": 4}
        if rounded and var.dtype == np.float64 and var.size >= ROUNDED_SIZE:
            encoding[v].update(quantize_mode="BitRound", significant_digits=ROUNDED_BITS)
        if var.ndim >= 2 and var.dims[0] == "sample" and all(var.shape):
            encoding[v]["chunksizes"] = (1, *var.shape[1:])
    return encoding


#: a dataset whose netCDF-4 file is smaller than this (bytes) is also tried in netCDF's
#: 64-bit data format (CDF5), which carries none of HDF5's few kB of structure per variable, and
#: the smaller file of the two is kept (:func:`write_netcdf`)
SMALL_FILE = 64_000
#: the integer type a CDF5 file's variable was written from (xarray writes netCDF-3 int32)
DTYPE_ATTR = "ssm_dtype"


def write_netcdf(ds, path) -> Path:
    """Write ``ds`` to ``path`` as netCDF-4 with :func:`netcdf_encoding`; when that file is
    under :data:`SMALL_FILE`, the values it holds are written again as CDF5 (uncompressed, no
    HDF5 structure), kept instead when smaller and read back identical. A reader opens either
    the same way (``xr.open_dataset(engine="netcdf4")``) and, through :func:`as_read`, the same
    dataset. On the 24-aorta demo the registry's 273 files under 64 kB (the parts' ends, loops,
    centerlines, holes and scale factors, the model's evaluations) go from 8.1 to 3.0 MB, 249
    of them as CDF5."""
    import xarray as xr

    path = Path(path)
    ds.to_netcdf(path, engine="netcdf4", encoding=netcdf_encoding(ds))
    if path.stat().st_size >= SMALL_FILE:
        return path
    with xr.open_dataset(path, engine="netcdf4") as f:
        stored = as_read(f.load())
    plain = stored.copy()
    for var in plain.variables.values():
        var.encoding = {}
        if var.dtype.kind in "iu" and var.dtype != np.int32:  # xarray writes netCDF-3 int32
            var.attrs[DTYPE_ATTR] = var.dtype.str
    alt = path.with_name(path.name + ".cdf5")
    try:
        plain.to_netcdf(alt, engine="netcdf4", format="NETCDF3_64BIT_DATA")
        if alt.stat().st_size < path.stat().st_size:
            with xr.open_dataset(alt, engine="netcdf4") as f:
                again = as_read(f.load())
            same = again.identical(stored) and all(
                again[v].dtype == stored[v].dtype for v in stored.variables
            )
            if same:
                os.replace(alt, path)
    except (ValueError, TypeError, RuntimeError, OverflowError):
        pass  # something netCDF-3 cannot hold: the netCDF-4 file stays
    finally:
        alt.unlink(missing_ok=True)
    return path


def as_read(ds):
    """``ds`` as a reader sees it: without the attribute netCDF adds to a rounded variable
    (it describes the file, not the data; a dataset compared with or stored as a change of
    one read back must not differ by it), and a CDF5 file's (:func:`write_netcdf`) integers
    in the type they were written from and its text as numpy strings, as netCDF-4's."""
    for name, var in list(ds.variables.items()):
        var.attrs.pop(ROUNDED_ATTR, None)
        dtype = var.attrs.pop(DTYPE_ATTR, None)
        if dtype is not None:
            ds[name] = var.astype(np.dtype(str(dtype)))
        elif var.dtype == object and var.size and _is_text(var):
            ds[name] = var.astype(str)  # a CDF5 file's text, as netCDF-4's reads (numpy str)
    return ds


#: a base is used only when the variables it spares weigh at least this much (bytes)
MIN_SPARED = 4096


#: a dataset with these per-sample variables (one sample: a factor and an xyz origin) may
#: hold its base's points scaled about the origin, which are then not stored again (stage 04)
SIMILARITY = ("scale_factor", "scale_origin")


def _scaled(base_values, ds):
    """``base_values`` scaled as ``ds``'s :data:`SIMILARITY` says, as stage 04 computes it:
    origin + factor * (points - origin)."""
    f, o = (ds[v].values for v in SIMILARITY)
    origin = np.asarray(o, dtype=np.float64).reshape(3)
    return origin + float(np.asarray(f).reshape(())) * (base_values - origin)


def _is_scaled(var, base_var, ds) -> bool:
    if not all(v in ds.variables and ds[v].size in (1, 3) for v in SIMILARITY):
        return False
    if var.dims != base_var.dims or var.shape != base_var.shape or var.shape[-1:] != (3,):
        return False
    if var.dtype != np.float64 or base_var.dtype != np.float64 or var.attrs != base_var.attrs:
        return False
    return bool(np.array_equal(var.values, _scaled(base_var.values, ds)))


#: a mesh that keeps its base's points and faces as they are, but not all of them, with points
#: and faces of its own (stage 01's parent: the cohort's mesh less its head vessels, plus the
#: points and faces that fill their holes) is stored as the index of each of its points and
#: faces in the base (-1: its own) and its own points and faces only (:func:`mesh_subset_of`)
SUBSET_VARS = {"points": ("base_point", "own_points"), "faces": ("base_face", "own_faces")}


def _rows_in(rows: np.ndarray, base_rows: np.ndarray) -> np.ndarray:
    """For each row of ``rows``, the index of a row of ``base_rows`` with the same bytes, or
    -1 (sorted search over the rows as opaque byte strings: exact, no tolerance)."""
    if rows.dtype != base_rows.dtype or rows.shape[1:] != base_rows.shape[1:] or not len(base_rows):
        return np.full(len(rows), -1, dtype=np.int32)
    row = np.dtype((np.void, rows.dtype.itemsize * int(np.prod(rows.shape[1:]))))
    b = np.ascontiguousarray(base_rows).view(row).ravel()
    r = np.ascontiguousarray(rows).view(row).ravel()
    order = np.argsort(b, kind="stable")
    at = order[np.minimum(np.searchsorted(b[order], r), len(b) - 1)]
    return np.where(b[at] == r, at, -1).astype(np.int32)


def mesh_subset_of(ds, base):
    """``ds`` with its mesh (``points`` (point, xyz), ``faces`` (face, corner)) stored as what
    it takes from ``base``'s mesh and what it adds (:data:`SUBSET_VARS`): ``base_point``,
    ``own_points``, ``base_face`` (a face whose corners are base points, in the base's
    order) and ``own_faces``; or None when that spares less than :data:`MIN_SPARED` bytes or
    would not give ``ds``'s mesh back bit for bit, or when the mesh is the base's own.
    :func:`mesh_from_subset` undoes it."""
    if not all(v in ds.variables and v in base.variables for v in SUBSET_VARS):
        return None
    if all(ds[v].identical(base[v]) for v in SUBSET_VARS):
        return None  # the base's mesh itself: changes_of leaves it out whole
    points, faces = ds["points"].values, ds["faces"].values
    if points.ndim != 2 or faces.ndim != 2 or faces.dtype.kind not in "iu":
        return None
    base_point = _rows_in(points, base["points"].values)
    if not (base_point >= 0).any():
        return None
    mapped = np.where(base_point[faces] >= 0, base_point[faces], -1).astype(faces.dtype)
    base_face = _rows_in(mapped, base["faces"].values.astype(faces.dtype, copy=False))
    base_face[(mapped < 0).any(axis=1)] = -1
    pd, fd = ds["points"].dims, ds["faces"].dims
    encoded = ds.drop_vars(list(SUBSET_VARS)).assign(
        base_point=(pd[0], base_point),
        own_points=(("own_" + pd[0], pd[1]), points[base_point < 0], ds["points"].attrs),
        base_face=(fd[0], base_face),
        own_faces=(("own_" + fd[0], fd[1]), faces[base_face < 0], ds["faces"].attrs),
    )
    if (
        ds["points"].nbytes
        + ds["faces"].nbytes
        - sum(encoded[v].nbytes for w in SUBSET_VARS.values() for v in w)
        < MIN_SPARED
    ):
        return None
    back = mesh_from_subset(encoded, base)
    if not (back["points"].identical(ds["points"]) and back["faces"].identical(ds["faces"])):
        return None
    return encoded


def mesh_from_subset(own, base):
    """The dataset :func:`mesh_subset_of` stored: ``points`` and ``faces`` rebuilt from
    ``base``'s and ``own``'s, in place of ``own``'s subset variables."""
    base_point, base_face = own["base_point"].values, own["base_face"].values
    bp = base["points"].values
    points = np.empty((len(base_point), bp.shape[1]), dtype=own["own_points"].dtype)
    taken = base_point >= 0
    points[taken] = bp[base_point[taken]]
    points[~taken] = own["own_points"].values
    where = np.full(len(bp), -1, dtype=np.int64)  # base point -> its index here
    where[base_point[taken]] = np.flatnonzero(taken)
    own_faces = own["own_faces"].values
    faces = np.empty((len(base_face), own_faces.shape[1]), dtype=own_faces.dtype)
    kept = base_face >= 0
    faces[kept] = where[base["faces"].values[base_face[kept]]]
    faces[~kept] = own_faces
    pd = (own["base_point"].dims[0], own["own_points"].dims[1])
    fd = (own["base_face"].dims[0], own["own_faces"].dims[1])
    return own.drop_vars([v for w in SUBSET_VARS.values() for v in w]).assign(
        points=(pd, points, own["own_points"].attrs),
        faces=(fd, faces, own["own_faces"].attrs),
    )


def magnitudes_of(ds):
    """(``ds`` without the float variables that are another variable's absolute value, bit
    for bit, ``{name: {"of": that variable, "attrs": its attributes}}``): stage 06's geodesic
    distance is its signed distance's magnitude (gsdf = membership * gdf), half of what its
    parts would store again. Values rounded on the way (:data:`ROUNDED_BITS`) keep this, since
    the rounding is the same for a value and its negative. :func:`with_magnitudes` undoes it."""
    found = {}
    for v in ds.data_vars:
        var = ds[v]
        if var.dtype.kind != "f" or var.size < ROUNDED_SIZE or v in found:
            continue
        if not all(isinstance(a, str | int | float) for a in var.attrs.values()):
            continue  # the attributes go into part.json
        for w in ds.data_vars:
            other = ds[w]
            if w == v or w in found or other.dims != var.dims or other.dtype != var.dtype:
                continue
            values = other.values
            if (values < 0).any() and np.array_equal(var.values, np.abs(values)):
                found[str(v)] = {"of": str(w), "attrs": dict(var.attrs)}
                break
    return (ds.drop_vars(list(found)), found) if found else (ds, {})


def with_magnitudes(ds, magnitudes):
    """``ds`` with the variables :func:`magnitudes_of` left out put back."""
    for v, m in magnitudes.items():
        of = ds[m["of"]]
        ds[v] = (of.dims, np.abs(of.values), m["attrs"])
    return ds


def changes_of(ds, base):
    """(``ds`` without the variables identical to ``base``'s, the names of ``base``'s variables
    that ``ds`` lacks, the variables that are ``base``'s scaled by ``ds``'s
    :data:`SIMILARITY`, exactly), or (``ds``, None, []) when that would spare less than
    :data:`MIN_SPARED` bytes. :func:`overlay` undoes it."""
    same = [v for v in ds.variables if v in base.variables and ds[v].identical(base[v])]
    scaled = [
        str(v)
        for v in ds.data_vars
        if v in base.variables and v not in same and _is_scaled(ds[v], base[v], ds)
    ]
    if sum(ds[v].nbytes for v in same + scaled) < MIN_SPARED:
        return ds, None, []
    drop = sorted(str(v) for v in base.variables if v not in ds.variables)
    return ds.drop_vars(same + scaled), drop, scaled


def overlay(base, own, drop, scaled=()):
    """The dataset :func:`changes_of` took apart: ``base`` without ``drop``, ``scaled``
    variables scaled, with ``own``'s variables over it, and ``own``'s attributes."""
    import xarray as xr

    kept = base.drop_vars([v for v in base.variables if v in own.variables or v in drop])
    for v in scaled:
        kept[v] = kept[v].copy(data=_scaled(kept[v].values, own))
    out = xr.merge([own, kept], compat="no_conflicts", join="exact", combine_attrs="override")
    out.attrs = dict(own.attrs)
    return out


def head_of(ds, other):
    """The leading rows of ``other`` along each dimension ``ds`` shares with it
    ({dim: length}), when ``ds`` is at most as long as ``other`` in all of them, else None: a
    mesh that another mesh of its part extends (the parent with its holes, the same parent
    with the holes filled) is that mesh's first points and faces."""
    size = {d: int(ds.sizes[d]) for d in ds.dims if d in other.dims}
    if not size or any(n > other.sizes[d] for d, n in size.items()):
        return None
    return size


def _head(ds, size):
    return ds.isel({d: slice(0, n) for d, n in size.items()})


def _sha256(path: Path) -> tuple[str, int]:
    from ssm_lib.pipeline.registry import _sha256_file

    return _sha256_file(path)


class PartStore:
    """The part store of a registry root (``<root>/samples``). The constructor only stores
    the path."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    @property
    def folder(self) -> Path:
        return self.root / STORE

    def path(self, stage: str, key: str) -> Path:
        if not (len(key) == KEY_LENGTH and all(c in "0123456789abcdef" for c in key)):
            raise ValueError(f"invalid part key {key!r}")
        return self.folder / stage / key

    def record(self, stage: str, key: str) -> dict | None:
        """The part's ``part.json``, or None when there is no complete part."""
        try:
            return json.loads((self.path(stage, key) / PART_META).read_text())
        except (OSError, ValueError):
            return None

    def meta_digest(self, stage: str, key: str) -> str:
        """sha256 of the part's ``part.json`` (what an entry's part index records)."""
        return _sha256(self.path(stage, key) / PART_META)[0]

    def check(self, stage: str, key: str, digest: str | None = None) -> dict:
        """The part's record after checking it and its files (and, given ``digest``, that its
        ``part.json`` is the one an entry recorded). Raises :class:`CorruptPartError`."""
        where = f"part {stage}/{key}"
        folder = self.path(stage, key)
        rec = self.record(stage, key)
        if rec is None or rec.get("key") != key or rec.get("stage") != stage:
            raise CorruptPartError(f"{where} ({folder}) has no readable {PART_META}")
        if digest is not None and self.meta_digest(stage, key) != digest:
            raise CorruptPartError(f"{where}: its {PART_META} is not the one its entry recorded")
        for rel, r in rec.get("files", {}).items():
            p = folder / rel
            if not p.is_file():
                raise CorruptPartError(f"{where}: {rel} is missing")
            if _sha256(p) != (r["sha256"], r["size"]):
                raise CorruptPartError(f"{where}: {rel} changed (sha256 or size)")
        for name, h in rec.get("heads", {}).items():
            if f"{h['of']}.nc" not in rec.get("files", {}) or h["of"] in rec.get("heads", {}):
                raise CorruptPartError(f"{where}: {name} is stored as rows of a missing dataset")
        for name, b in rec.get("bases", {}).items():  # its files are checked when it is read
            try:
                same = self.meta_digest(b["stage"], b["key"]) == b["sha256"]
            except (OSError, ValueError):
                same = False
            if not same:
                raise CorruptPartError(
                    f"{where}: {name} is stored as a change of part {b['stage']}/{b['key']}, "
                    "which is missing or changed"
                )
        return rec

    def bases(self, stage: str, key: str) -> list[tuple[str, str]]:
        """(stage, key) of the parts this one's datasets are stored as changes of (see
        :meth:`write`), and of theirs, recursively."""
        out, todo = [], [(stage, key)]
        while todo:
            rec = self.record(*todo.pop()) or {}
            for b in rec.get("bases", {}).values():
                if (b["stage"], b["key"]) not in out:
                    out.append((b["stage"], b["key"]))
                    todo.append((b["stage"], b["key"]))
        return out

    def valid(self, stage: str, key: str) -> bool:
        """Whether a whole, unchanged part is stored under ``key``."""
        try:
            self.check(stage, key)
            return True
        except CorruptPartError:
            return False

    def write(
        self,
        stage: str,
        key: str,
        sample: str,
        datasets: Mapping[str, Any],
        bases: Mapping[str, tuple[str, str, str, Any]] | None = None,
    ) -> str:
        """Store ``{name: Dataset}`` (one sample) as the part ``key``; returns the sha256 of its
        ``part.json``. Written into a temporary folder and renamed into place; an existing whole
        part is kept (same key, same content), a corrupt one is moved aside first.

        ``bases`` ({name: (stage, key, sha256 of its part.json, its dataset[, the dataset as
        :func:`mesh_subset_of` it, when already computed])}): the sample's dataset of the
        same name in an input part. Only what differs from it is
        stored: the variables identical to the base's are left out, and the base's variables
        the dataset does not have are listed to drop (:meth:`read` puts them together again).
        A stage that adds xi and eta to its input mesh stores xi and eta, not the mesh again;
        one that scales its input's points (:data:`SIMILARITY`) stores the factor and origin.

        A dataset that is the leading rows of an earlier one of the same part (:func:`head_of`,
        in ``datasets``' order, that one not itself stored so) is stored as a change of those
        rows when that is smaller, recorded under ``heads``: the parent with its holes is
        the first points and faces of the parent with the holes filled. A variable that is
        another's absolute value is stored as that (:func:`magnitudes_of`, under
        ``magnitudes``)."""
        final = self.path(stage, key)
        if self.valid(stage, key):
            return self.meta_digest(stage, key)
        tmp = self.folder / ".tmp" / f"{stage}-{key}-{secrets.token_hex(4)}"
        tmp.mkdir(parents=True)
        try:
            files, based, heads, whole, magnitudes = {}, {}, {}, {}, {}
            for name, ds in datasets.items():
                full = ds
                if name in (bases or {}):
                    b_stage, b_key, b_digest, base, *known = bases[name]
                    subset = known[0] if known else mesh_subset_of(ds, base)
                    ds, drop, scaled = changes_of(ds if subset is None else subset, base)
                    if drop is None and subset is not None:
                        ds = subset  # no variable the same, but the mesh is mostly the base's
                    if subset is not None:  # the base's variables this dataset has not
                        drop = sorted(str(v) for v in base.variables if v not in full.variables)
                    if drop is not None:
                        based[name] = (
                            {"stage": b_stage, "key": b_key, "sha256": b_digest, "drop": drop}
                            | ({"scaled": scaled} if scaled else {})
                            | ({"subset": True} if subset is not None else {})
                        )
                for other, ods in whole.items():  # the leading rows of an earlier dataset?
                    size = head_of(full, ods)
                    if size is None:
                        continue
                    own, drop, scaled = changes_of(full, _head(ods, size))
                    if drop is not None and not scaled and own.nbytes < ds.nbytes:
                        ds = own
                        based.pop(name, None)
                        heads[name] = {"of": other, "size": size, "drop": drop}
                if name not in heads:
                    whole[name] = full
                ds, found = magnitudes_of(ds)
                if found:
                    magnitudes[name] = found
                target = tmp / f"{name}.nc"
                write_netcdf(ds, target)
                digest, size = _sha256(target)
                files[target.name] = {"sha256": digest, "size": size}
            record = {"stage": stage, "key": key, "sample": sample, "files": files}
            if based:
                record["bases"] = based
            if heads:
                record["heads"] = heads
            if magnitudes:
                record["magnitudes"] = magnitudes
            (tmp / PART_META).write_text(canonical_json(record) + "\n")
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():  # corrupt (checked above): set aside, never reused
                aside = self.folder / ".corrupt" / f"{stage}-{key}-{secrets.token_hex(3)}"
                aside.parent.mkdir(parents=True, exist_ok=True)
                os.rename(final, aside)
            try:
                os.rename(tmp, final)
            except OSError:
                if not self.valid(stage, key):  # another writer's whole part is as good
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return self.meta_digest(stage, key)

    def read(self, stage: str, key: str, name: str, digest: str | None = None):
        """One sample's dataset ``name`` from the part ``key``, loaded (checked first)."""
        import xarray as xr

        rec = self.check(stage, key, digest)
        if f"{name}.nc" not in rec["files"]:
            raise KeyError(name)
        with xr.open_dataset(self.path(stage, key) / f"{name}.nc", engine="netcdf4") as ds:
            own = as_read(ds.load())
        if name in rec.get("magnitudes", {}):
            own = with_magnitudes(own, rec["magnitudes"][name])
        h = rec.get("heads", {}).get(name)
        if h is not None:
            return overlay(_head(self.read(stage, key, h["of"]), h["size"]), own, h["drop"])
        b = rec.get("bases", {}).get(name)
        if b is None:
            return own
        base = self.read(b["stage"], b["key"], name, b["sha256"])
        if b.get("subset"):
            own = mesh_from_subset(own, base)
        return overlay(base, own, b["drop"], b.get("scaled", ()))

    def keys(self, stage: str | None = None) -> list[tuple[str, str]]:
        """(stage, key) of every folder in the store (whole or not)."""
        if not self.folder.is_dir():
            return []
        stages = [stage] if stage else sorted(p.name for p in self.folder.iterdir())
        return [
            (s, p.name)
            for s in stages
            if not s.startswith(".") and (self.folder / s).is_dir()
            for p in sorted((self.folder / s).iterdir())
            if p.is_dir()
        ]

    def size(self, stage: str, key: str) -> int:
        return sum(p.stat().st_size for p in self.path(stage, key).iterdir() if p.is_file())


def read_index(entry_path: Path) -> dict:
    """A per-sample entry's ``parts.json``: {"datasets": [...], "parts": {sample: {key,
    sha256}}} (samples in order)."""
    return json.loads((entry_path / PARTS_FILE).read_text())


def assemble(store: PartStore, stage: str, index: Mapping, name: str, samples=None):
    """Dataset ``name`` of a per-sample entry (its ``parts.json`` ``index``), over ``samples``
    (default all, in the entry's order)."""
    parts = index["parts"]
    wanted = list(parts) if samples is None else [str(s) for s in samples]
    unknown = [s for s in wanted if s not in parts]
    if unknown:
        raise KeyError(f"samples {unknown} are not in the entry")
    pieces = []
    for s in wanted:
        rec = parts[s]
        try:
            pieces.append(store.read(stage, rec["key"], name, rec["sha256"]))
        except KeyError:
            continue  # this sample has no such dataset (e.g. no ground truth)
    if not pieces:
        return None
    return concat_parts(pieces, name)


# ------------------------------------------------------------------------------------------------
# The per-sample work: in a worker, from the store to the store


class SampleInputs:
    """One sample's parts in a stage's inputs, read on demand (and checked) where the sample
    is computed: a worker reads its own inputs from the registry, not from the kernel."""

    def __init__(self, root, sample: str, parts: Mapping[str, tuple[str, str]]):
        self.store = PartStore(root)
        self.sample = sample
        self.parts = dict(parts)  # {input stage: (part key, sha256 of its part.json)}
        self.loaded: dict[tuple[str, str], Any] = {}  # what the task read, the bases to offer

    def has(self, stage: str, name: str = "data") -> bool:
        if stage not in self.parts:
            return False
        rec = self.store.record(stage, self.parts[stage][0]) or {}
        return f"{name}.nc" in rec.get("files", {})

    def load(self, stage: str, name: str = "data"):
        if stage not in self.parts:
            raise KeyError(f"sample {self.sample} has no part in stage {stage}")
        if (stage, name) not in self.loaded:
            key, digest = self.parts[stage]
            self.loaded[stage, name] = self.store.read(stage, key, name, digest)
        return self.loaded[stage, name].copy(deep=True)  # the task may change it in place

    def bases(self, datasets: Mapping[str, Any]) -> dict[str, tuple[str, str, str, Any]]:
        """For each of ``datasets``, the input dataset of the same name the task read that
        shares the most with it (bytes of identical variables): what
        :meth:`PartStore.write` stores it as a change of, with the dataset as a subset of
        its mesh (:func:`mesh_subset_of`, None for none) when that was computed here: the
        write does not compute it again."""
        out = {}
        for name, ds in datasets.items():
            best = 0
            for (stage, read), base in self.loaded.items():
                if read != name:
                    continue
                same = [v for v in ds.variables if v in base.variables and ds[v].identical(base[v])]
                spared = sum(ds[v].nbytes for v in same)
                known = ()
                if "points" not in same:
                    known = (subset := mesh_subset_of(ds, base),)
                    if subset is not None:
                        spared += sum(ds[v].nbytes for v in SUBSET_VARS) - sum(
                            subset[v].nbytes for w in SUBSET_VARS.values() for v in w
                        )
                if spared > best:
                    best = spared
                    out[name] = (stage, *self.parts[stage], base, *known)
        return out


def run_part(job):
    """One sample of a per-sample stage, where a worker runs it: ``job`` is (registry root,
    stage, sample, part key, {input stage: (key, sha256)}, task, argument). ``task(sample,
    SampleInputs, argument)`` returns (that sample's datasets, a small summary); the datasets
    are stored as the sample's part here, and only (sha256 of its part.json, summary) goes
    back to the kernel."""
    root, stage, sample, key, parts, task, arg = job
    inputs = SampleInputs(root, sample, parts)
    datasets, summary = task(sample, inputs, arg)
    return PartStore(root).write(stage, key, sample, datasets, inputs.bases(datasets)), summary


def run_on_inputs(job):
    """What a worker computes from one sample's stored input parts for a cohort stage (which
    stores nothing per sample): ``job`` is (registry root, sample, {input stage: (key,
    sha256)}, task, argument); returns ``task(sample, SampleInputs, argument)``."""
    root, sample, parts, task, arg = job
    return task(sample, SampleInputs(root, sample, parts), arg)
