"""Stage 00, cohort: build the cohort (a folder of meshes, or the synthetic one) as datasets.

The per-sample work is :mod:`ssm_lib.pipeline.steps.ingest`; this module runs it over a cohort (in parallel,
one failure per bad sample) and turns the result into the stage's registry datasets:

- ``data``: the opened meshes as CF ragged arrays (:func:`ssm_lib.io.dataset.meshes_to_dataset`),
  with the per-vertex ground-truth ``label`` for synthetic samples;
- ``ends``: one row per vessel end (sample, name, role, branch, centre, normal, radius, ...);
- ``truth`` (synthetic only): each sample's ground truth as canonical JSON.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import xarray as xr

from ssm_lib.io.dataset import meshes_to_dataset, set_provenance
from ssm_lib.io.mesh_files import (
    INPUT_SUFFIXES,
    cohort_folders,
    input_suffix,
    list_meshes,
    path_problem,
    samples_by_id,
)


def source_fingerprint(source: str) -> dict:
    """Content hash of a cohort folder (mesh files and their sidecars), so an entry id changes
    when a mesh changes; ``{}`` for the synthetic cohort (its parameters say it all)."""
    if source == "synthetic":
        return {}
    list_meshes(source)  # a missing folder or one with no mesh is named as the cohort folder
    folder = Path(source)
    h = hashlib.sha256()
    files = sorted(
        (
            p
            for d in cohort_folders(folder)
            for p in d.iterdir()
            if input_suffix(p) in INPUT_SUFFIXES + (".json", ".yaml", ".yml")
        ),
        key=lambda p: p.relative_to(folder).as_posix(),
    )
    for p in files:
        h.update(p.relative_to(folder).as_posix().encode() + b"\0")
        _hash_file(h, p)
    return {"source_sha256": h.hexdigest(), "source_files": len(files)}


def _hash_file(h, p: Path) -> None:
    """``p``'s bytes into the hash ``h``. An unreadable path (a broken link, a folder named
    x.vtp) is hashed by its reason: it is one refused sample of the stage, not the end of the
    run, and fixing it changes the hash."""
    problem = path_problem(p)
    if problem is None:
        try:
            with open(p, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
        except OSError as exc:
            problem = f"{p.name} cannot be read ({exc.strerror})"
    if problem is not None:
        h.update(b"unreadable\0" + problem.encode())
    h.update(b"\0")


def ingest_synthetic_sample(job):
    """One synthetic sample: (AortaParams, sample id, ingest kwargs) -> (IngestedSample, truth)."""
    from ssm_lib import synthetic
    from ssm_lib.pipeline.steps.ingest import ingest_surface

    params, sid, kwargs = job
    aorta = synthetic.make_aorta(params, sid)
    res = ingest_surface(aorta.to_polydata(), sid, source="synthetic", **kwargs)
    return res, aorta.ground_truth_json()


def ingest_file_sample(job):
    """One mesh file: (path, ingest kwargs) -> (IngestedSample, None)."""
    from ssm_lib.pipeline.steps.ingest import ingest_file

    path, kwargs = job
    return ingest_file(path, **kwargs), None


def _file_digest(path: Path) -> str:
    """sha256 of a sample's file and its sidecars (``<sample>.json``/``.yaml``/``.yml``, as
    :func:`ssm_lib.io.mesh_files.read_sidecar` finds them)."""
    from ssm_lib.io.mesh_files import sample_id

    h = hashlib.sha256()
    sid = sample_id(path)
    for p in [path] + [path.parent / f"{sid}{x}" for x in (".json", ".yaml", ".yml")]:
        h.update(p.name.encode() + b"\0")
        if p != path and not p.is_file():
            h.update(b"absent\0")
            continue
        _hash_file(h, p)
    return h.hexdigest()


def cohort_items(
    source: str = "synthetic",
    n_synthetic: int = 24,
    seed: int = 0,
    ends: str = "open",
    units: str = "",
    keep_largest: bool = False,
    distal_cut: str = "auto",
    grid_mm: float = 1.0,
):
    """What stage 00 works on, before any sample runs: ``(func, items, sources, refused)``,
    with ``items`` {sample: argument of func}, ``sources`` {sample: hash of what the sample
    is made from (its file and sidecars, or its generator parameters)}, which keys its part
    (:mod:`ssm_lib.pipeline.parts`), and ``refused`` {sample: SampleError} (unreadable paths,
    clashing ids)."""
    import dataclasses

    from ssm_lib import synthetic
    from ssm_lib.io.canonical import canonical_json
    from ssm_lib.pipeline.steps.ingest import ingest_options

    kw = ingest_options(units, keep_largest, distal_cut)
    if source == "synthetic":
        if int(n_synthetic) < 1:
            raise ValueError(
                f"[cohort] n_synthetic={n_synthetic}: the synthetic cohort needs at "
                "least 1 aorta (at least 3 for a shape model)"
            )
        if not float(grid_mm) > 0:
            raise ValueError(f"[cohort] grid_mm={grid_mm}: the marching grid must be > 0 mm")
        params = [
            dataclasses.replace(p, grid_spacing=float(grid_mm))
            for p in synthetic.cohort_params(n_synthetic, seed=seed, ends=ends)
        ]
        items = {sid: (p, sid, kw) for p, sid in zip(params, synthetic.sample_ids(n_synthetic))}
        sources = {
            sid: hashlib.sha256(canonical_json(dataclasses.asdict(p)).encode()).hexdigest()
            for sid, (p, _, _) in items.items()
        }
        return ingest_synthetic_sample, items, sources, {}
    paths, refused = samples_by_id(list_meshes(source))
    items = {sid: (p, kw) for sid, p in paths.items()}
    sources = {sid: _file_digest(Path(p)) for sid, p in paths.items()}
    return ingest_file_sample, items, sources, refused


def cohort_datasets(done: dict, parameters: dict) -> dict[str, xr.Dataset]:
    """The stage's datasets from ``{sample: (IngestedSample, truth json or None)}`` (see the
    module docstring)."""
    samples = list(done)
    meshes = {}
    for sid in samples:
        res, _ = done[sid]
        m = res.mesh.copy()
        keep = {"label"} if res.source == "synthetic" else set()
        for name in list(m.point_data):
            if name not in keep:
                del m.point_data[name]
        m.cell_data.clear()
        m.field_data.clear()
        if "label" in m.point_data:  # a cut may interpolate it: labels stay integers
            m.point_data["label"] = np.rint(m.point_data["label"]).astype(np.int8)
        meshes[sid] = m
    data = meshes_to_dataset(meshes)
    data.attrs["title"] = "opened aorta surfaces of the cohort (stage 00)"
    set_provenance(data, "parameters", parameters)
    set_provenance(
        data, "notes", {sid: done[sid][0].aorta.notes + done[sid][0].warnings for sid in samples}
    )

    rows = [(sid, e) for sid in samples for e in done[sid][0].aorta.ends]
    ends = xr.Dataset(
        {
            "end_sample": ("end", np.array([s for s, _ in rows], dtype=object)),
            "end_name": ("end", np.array([e.name for _, e in rows], dtype=object)),
            "end_role": ("end", np.array([e.role for _, e in rows], dtype=object)),
            "end_branch": ("end", np.array([e.branch or "" for _, e in rows], dtype=object)),
            "end_opened": ("end", np.array([e.opened for _, e in rows], dtype=object)),
            "end_center": (
                ("end", "xyz"),
                np.array([e.center for _, e in rows]).reshape(-1, 3),
                {"units": "mm", "long_name": "centre of the end's boundary loop"},
            ),
            "end_normal": (
                ("end", "xyz"),
                np.array([e.normal for _, e in rows]).reshape(-1, 3),
                {"units": "1", "long_name": "outward unit normal of the end"},
            ),
            "end_radius": (
                "end",
                np.array([e.radius for _, e in rows], dtype=float),
                {"units": "mm", "long_name": "mean radius of the end's loop"},
            ),
            "end_junction": (
                "end",
                np.array([e.junction_mm for _, e in rows], dtype=float),
                {
                    "units": "mm",
                    "long_name": "abscissa along the main centerline "
                    "from the root where the end's vessel joins it",
                },
            ),
        },
        coords={"xyz": ["x", "y", "z"]},
    )
    # The medial paths (tip to root) let the next stage rebuild each opened aorta without
    # a new skeleton: one ragged path per end, and the main path per sample.
    paths = [np.asarray(e.path if e.path is not None else np.zeros((0, 3)), float) for _, e in rows]
    mains = [np.asarray(done[sid][0].aorta.main_path, float) for sid in samples]
    ends["end_path_count"] = (
        "end",
        np.array([len(p) for p in paths], dtype=np.int64),
        {"sample_dimension": "end_path_point", "long_name": "points of each end's medial path"},
    )
    ends["end_path"] = (
        ("end_path_point", "xyz"),
        np.vstack(paths + [np.zeros((0, 3))]),
        {"units": "mm", "long_name": "medial path of each end, tip to root"},
    )
    ends["main_sample"] = ("main", np.array(samples, dtype=object))
    ends["main_path_count"] = (
        "main",
        np.array([len(p) for p in mains], dtype=np.int64),
        {"sample_dimension": "main_path_point"},
    )
    ends["main_path"] = (
        ("main_path_point", "xyz"),
        np.vstack(mains + [np.zeros((0, 3))]),
        {"units": "mm", "long_name": "medial path from the root to the outlet"},
    )
    ends["superior"] = (
        ("main", "xyz"),
        np.array([done[sid][0].aorta.superior for sid in samples]).reshape(-1, 3),
        {"units": "1", "long_name": "superior direction of each sample"},
    )
    ends.attrs["title"] = "vessel ends of each sample (stage 00)"
    out = {"data": data, "ends": ends}
    truths = {sid: done[sid][1] for sid in samples if done[sid][1] is not None}
    if truths:
        out["truth"] = xr.Dataset(
            {
                "ground_truth": (
                    "sample",
                    np.array([truths[s] for s in truths], dtype=object),
                    {"long_name": "synthetic ground truth as canonical JSON"},
                )
            },
            coords={"sample": list(truths)},
        )
    return out


def summarize(data: xr.Dataset, ends: xr.Dataset, failed: dict[str, str] | None = None) -> str:
    """A plain-text table of a cohort entry: per sample its vertices, ends and arch branches."""
    samples = [str(s) for s in data["sample"].values]
    counts = dict(zip(samples, data["point_count"].values.tolist()))
    es = np.asarray(ends["end_sample"].values, dtype=str)
    lines = [f"{'sample':32s} {'vertices':>8s} {'ends':>4s}  branches"]
    branches_total = 0
    for sid in samples:
        mine = es == sid
        names = []
        for b, _j in sorted(
            zip(
                np.asarray(ends["end_branch"].values, dtype=str)[mine],
                ends["end_junction"].values[mine],
            ),
            key=lambda t: t[1],
        ):
            if b and b not in names:
                names.append(b)
        branches_total += len(names)
        lines.append(f"{sid:32s} {counts[sid]:8d} {int(mine.sum()):4d}  {'+'.join(names) or '-'}")
    for sid, err in sorted((failed or {}).items()):
        lines.append(f"{sid:32s} FAILED  {err}")
    v = list(counts.values())
    lines.append(
        f"{len(samples) + len(failed or {})} samples: {len(samples)} in the cohort, "
        f"{len(failed or {})} refused; vertices {min(v) if v else 0}-{max(v) if v else 0}"
        f"; ends {len(es)}; arch branches {branches_total}"
    )
    return "\n".join(lines)


def _ragged(values: np.ndarray, counts: np.ndarray) -> list[np.ndarray]:
    off = np.concatenate([[0], np.cumsum(counts)])
    return [values[off[i] : off[i + 1]] for i in range(len(counts))]


def opened_aortas(data: xr.Dataset, ends: xr.Dataset, samples=None) -> dict:
    """The cohort entry's opened aortas again: ``{sample: OpenedAorta}`` with their named ends
    and medial paths, as the ingest left them (see :func:`cohort_datasets`)."""
    from ssm_lib.geometry.ends import OpenedAorta, VesselEnd
    from ssm_lib.io.dataset import dataset_to_meshes

    meshes = dataset_to_meshes(data, samples)
    if "main_path" not in ends:
        raise ValueError(
            "the cohort entry has no medial paths (it was written by an older "
            "version): run the cohort stage again"
        )
    end_paths = _ragged(ends["end_path"].values, ends["end_path_count"].values)
    mains = dict(
        zip(
            np.asarray(ends["main_sample"].values, dtype=str),
            _ragged(ends["main_path"].values, ends["main_path_count"].values),
        )
    )
    sup = dict(zip(np.asarray(ends["main_sample"].values, dtype=str), ends["superior"].values))
    es = np.asarray(ends["end_sample"].values, dtype=str)
    out = {}
    for sid, mesh in meshes.items():
        rows = np.flatnonzero(es == sid)
        vessel_ends = [
            VesselEnd(
                str(ends["end_name"].values[i]),
                str(ends["end_role"].values[i]),
                ends["end_center"].values[i],
                ends["end_normal"].values[i],
                float(ends["end_radius"].values[i]),
                str(ends["end_branch"].values[i]) or None,
                float(ends["end_junction"].values[i]),
                str(ends["end_opened"].values[i]),
                end_paths[i] if len(end_paths[i]) else None,
            )
            for i in rows
        ]
        out[sid] = OpenedAorta(mesh, vessel_ends, sup[sid], mains[sid])
    return out


def cohort_task(sample: str, inputs, arg):
    """Stage 00 for one sample, in a worker (:func:`ssm_lib.pipeline.parts.run_part`):
    ``arg`` = (ingest function, its item, parameters) -> (the sample's datasets, its summary
    row)."""
    func, item, parameters = arg
    res, truth = func(item)
    return cohort_datasets({sample: (res, truth)}, parameters), res.summary()
