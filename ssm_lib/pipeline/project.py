"""A new patient placed in a model: the mesh (or segmentation) run through the model's own
stages 00-08, with the model's parameters and its cohort's quantities, then projected.

The stages' per-sample functions are the ones ``ssm run`` uses, so a new mesh gets exactly the
treatment the training samples got, except where a stage pools the cohort: scaling uses the
model cohort's target length (stage 04), the ostium landmarks move to the model cohort's mean
place (stage 07), and the shape is aligned to the model's mean (stage 08: one rigid Procrustes
fit instead of GPA). Heavy imports stay in the functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ssm_lib.errors import SampleError


@dataclass
class ModelContext:
    """What putting a new mesh on a model's grid needs: the model, its stages' parameters
    (``{stage: {name: value}}``), the cohort's source, target length (mm) and ostium landmark
    target, the vessel slots and points per vessel, and the training samples' ids."""

    model: Any
    pca_id: str
    parameters: dict[str, dict]
    cohort_source: str
    target_length: float
    landmark_target: tuple | None
    slots: list[str]
    k: int
    sample_ids: list[str]
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))


def model_context(registry, ref: str = "latest") -> ModelContext:
    """The :class:`ModelContext` of the ``pca`` entry ``ref`` of ``registry`` (a
    :class:`ssm_lib.pipeline.registry.Registry`), from the entries of its lineage."""
    import json

    from ssm_lib.io.dataset import dataset_to_meshes
    from ssm_lib.pipeline.steps.remesh import sample_landmarks
    from ssm_lib.shape.model import ShapeModel

    lineage = {key.stage: registry.entry(key.stage, key.id) for key in registry.lineage("pca", ref)}
    params = {stage: dict(e.parameters) for stage, e in lineage.items()}
    mds = lineage["pca"].open_dataset("data")
    model = ShapeModel.from_dataset(mds)
    scale = lineage["scale"].open_dataset("data")
    target = sample_landmarks(
        dataset_to_meshes(lineage["gsdf"].open_dataset("data")),
        params["remesh"].get("landmarks", "ostia"),
    )[1]
    return ModelContext(
        model,
        lineage["pca"].key.id,
        params,
        str(params["cohort"].get("source", "")),
        float(scale.attrs["target_length_mm"]),
        target,
        list(json.loads(mds.attrs.get("vessel_slots", "[]"))),
        int(mds.attrs.get("vessel_k", 0)),
        [str(s) for s in mds["sample"].values],
        np.asarray(mds["grid_faces"].values, np.int64),
    )


def shape_of_mesh(path, ctx: ModelContext, reference=None) -> tuple[np.ndarray, dict]:
    """A mesh file or label map as one row of the model: (X (rows, 4) in the model's frame,
    what the stages found: ``sample``, ``parent`` (:class:`ssm_lib.geometry.parent.Parent`),
    ``scaled`` (the scaled parent with its fields), ``metrics`` (its morphometrics in its own
    mm, :func:`ssm_lib.geometry.morphometrics.morphometrics`), ``notes``).

    ``reference`` (rows, 4): the shape to align to (default the model's mean). Raises
    :class:`SampleError` naming the stage that refused the mesh."""
    import warnings

    from ssm_lib.geometry.ostium import OstiumLoop
    from ssm_lib.geometry.parent import patch_field
    from ssm_lib.geometry.scale import scale_mesh
    from ssm_lib.pipeline.steps.branches import branches_job
    from ssm_lib.pipeline.steps.gsdf import gsdf_job
    from ssm_lib.pipeline.steps.ingest import ingest_file, ingest_options
    from ssm_lib.pipeline.steps.parameterize import parameterize_job
    from ssm_lib.pipeline.steps.parent import anatomy_cuts, parent_job
    from ssm_lib.pipeline.steps.remesh import remesh_job
    from ssm_lib.pipeline.steps.vessels import vessels_job
    from ssm_lib.shape.align import proper_rotation

    p = ctx.parameters
    co, pa = p.get("cohort", {}), p.get("parent", {})

    def stage(name, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except SampleError as exc:
            raise exc.in_stage(name) from exc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        smp = stage(
            "cohort",
            ingest_file,
            path,
            **ingest_options(
                co.get("units", ""), co.get("keep_largest", False), co.get("distal_cut", "auto")
            ),
        )
        sid = smp.sample
        # a model made before the anatomical cuts has no such parameters: it cut nothing
        cuts = anatomy_cuts(
            float(pa.get("proximal_mm", 0.0)), float(pa.get("distal_mm", 0.0)), ctx.cohort_source
        )
        par, outlet = stage(
            "parent", parent_job, (sid, smp.aorta, "", pa.get("centerlines", "native"), cuts)
        )
        filled = par.filled.copy()
        filled.clear_data()
        filled.point_data["patch"] = patch_field(par)
        mesh, param = stage("parameterize", parameterize_job, (sid, filled, par.centerline, outlet))
        hpts = np.asarray(par.with_holes.points)
        loops = [(lp.branch, hpts[lp.vertices]) for lp in par.loops]
        mapped = stage("branches", branches_job, (sid, mesh, loops))
        factor = ctx.target_length / param.length
        origin = par.centerline.points.mean(axis=0)
        scaled = scale_mesh(mesh, factor, origin)
        spts = np.asarray(scaled.points)
        oloops = [OstiumLoop(sid, b, ids, spts[ids]) for b, ids, _ in mapped]
        g = p.get("gsdf", {})
        with_g, _ = stage(
            "gsdf",
            gsdf_job,
            (sid, scaled, oloops, g.get("method", "exact"), int(g.get("edge_samples", 3))),
        )
        r = p.get("remesh", {})
        grid = stage(
            "remesh",
            remesh_job,
            (sid, with_g, int(r.get("n_xi", 100)), int(r.get("n_eta", 100)), ctx.landmark_target),
        ).values
        rows = [grid]
        found = {}
        if ctx.slots:
            v = p.get("vessels", {})
            found = stage(
                "vessels",
                vessels_job,
                (sid, par.branch_centerlines, loops, par.centerline, factor, origin),
                int(v.get("k", 24)),
                float(v.get("max_length", 40.0)),
                float(v.get("min_length", 5.0)),
            )
            missing = [b for b in ctx.slots if b not in found]
            if missing:
                raise SampleError(
                    sid,
                    f"[vessels] no {', '.join(missing)}: the model has head vessels "
                    f"{', '.join(ctx.slots)}",
                    "project it into a parent-only model (pca.vessels=none)",
                )
            rows += [np.column_stack([found[b].points, found[b].radius]) for b in ctx.slots]
    from ssm_lib.geometry.morphometrics import morphometrics

    lcca = found.get("LCCA")
    metrics = morphometrics(
        par.centerline,
        loops,
        smp.aorta.superior,
        np.asarray(par.filled.points),
        float(2.0 * np.median(lcca.radius[5:]) / factor) if lcca is not None else np.nan,
        {b: v.takeoff_angle for b, v in found.items()},
    )
    x = np.vstack(rows)
    ref = ctx.model.mean_ if reference is None else np.asarray(reference)
    n = len(grid)
    a, b = x[:n, :3], ref[:n, :3]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    rot = proper_rotation(a - ca, b - cb)
    x[:, :3] = (x[:, :3] - ca) @ rot + cb  # the vessel rows ride with the parent (stage 08)
    return x, {
        "sample": sid,
        "parent": par,
        "scaled": with_g,
        "metrics": metrics,
        "notes": smp.aorta.notes + smp.warnings + par.notes,
    }


@dataclass
class Placement:
    """Where one shape lies in a model (:func:`place`).

    Per mode (1..M): ``scores`` (mm), ``z`` (in standard deviations), ``percentile`` (of the
    normal distribution the model assumes, 0-100). ``mahalanobis`` over the first
    ``n_modes`` and its ``chi2_percentile`` (chi-square with ``n_modes`` degrees of freedom);
    ``errors`` (M + 1,): the mean point distance (mm) of the reconstruction from the first m
    modes to the shape, m = 0 (the mean) .. M; ``outside``: beyond the 99th percentile, and why.
    """

    sample: str
    scores: np.ndarray
    z: np.ndarray
    percentile: np.ndarray
    n_modes: int
    mahalanobis: float
    chi2_percentile: float
    errors: np.ndarray
    outside: list[str]


#: a shape is outside the cohort beyond this percentile of the model's distribution
OUTSIDE_PERCENTILE = 99.0


def default_modes(model, share: float = 0.9) -> int:
    """The fewest modes that explain ``share`` of the model's variance."""
    c = np.cumsum(model.explained_variance_ratio_)
    return int(min(np.searchsorted(c, share) + 1, len(c)))


def place(model, x: np.ndarray, sample: str = "", n_modes: int | None = None) -> Placement:
    """Place one aligned shape ``x`` (rows, 4) in ``model`` (a fitted ShapeModel)."""
    from scipy.stats import chi2, norm

    from ssm_lib.shape.model import point_distance

    m = default_modes(model) if n_modes is None else int(n_modes)
    if not 1 <= m <= model.n_components_:
        raise ValueError(f"n_modes must lie in 1..{model.n_components_}, got {m}")
    s = model.transform(x[None])[0]
    z = s / np.sqrt(model.explained_variance_)
    d = float(np.sqrt(np.sum(z[:m] ** 2)))
    p_chi = float(100.0 * chi2.cdf(d**2, m))
    errors = np.array(
        [
            point_distance(model.inverse_transform(s[:j]), x).mean()
            for j in range(model.n_components_ + 1)
        ]
    )
    outside = []
    if p_chi > OUTSIDE_PERCENTILE:
        outside.append(
            f"its Mahalanobis distance over {m} modes ({d:.2f}) is beyond the "
            f"{OUTSIDE_PERCENTILE:g}th percentile of chi-square({m})"
        )
    beyond = np.flatnonzero(np.abs(z[:m]) > norm.ppf(0.5 + OUTSIDE_PERCENTILE / 200.0))
    if len(beyond):
        outside.append(
            "its score on PC "
            + ", ".join(str(i + 1) for i in beyond)
            + f" lies beyond {norm.ppf(0.5 + OUTSIDE_PERCENTILE / 200.0):.2f} sd"
        )
    return Placement(sample, s, z, 100.0 * norm.cdf(z), m, d, p_chi, errors, outside)


def placement_text(pl: Placement, max_rows: int = 10) -> str:
    """The placement as the CLI prints it: one line per mode, then the summary."""
    lines = [f"{pl.sample}: its place in the model", "  mode   score mm   z-score   percentile"]
    for i in range(min(max_rows, len(pl.scores))):
        lines.append(f"  PC {i + 1:<3d}{pl.scores[i]:10.2f}{pl.z[i]:10.2f}{pl.percentile[i]:12.1f}")
    lines.append(
        f"  Mahalanobis distance over {pl.n_modes} modes: {pl.mahalanobis:.2f} "
        f"(chi-square percentile {pl.chi2_percentile:.1f})"
    )
    lines.append(
        f"  reconstruction error: {pl.errors[0]:.2f} mm from the mean, "
        f"{pl.errors[pl.n_modes]:.2f} mm with {pl.n_modes} modes, {pl.errors[-1]:.2f} mm with all "
        f"{len(pl.errors) - 1}"
    )
    lines.append(
        "  OUTSIDE the cohort: " + "; ".join(pl.outside)
        if pl.outside
        else f"  within the cohort (below the {OUTSIDE_PERCENTILE:g}th percentile)"
    )
    return "\n".join(lines)


def placement_dataset(pl: Placement, ctx: ModelContext, source: str):
    """The placement as a registry dataset (dims ``mode`` and ``n_modes``)."""
    import xarray as xr

    k = len(pl.scores)
    return xr.Dataset(
        {
            "score": ("mode", pl.scores, {"units": "mm", "long_name": "score on each mode"}),
            "z_score": ("mode", pl.z, {"units": "1", "long_name": "score in standard deviations"}),
            "percentile": (
                "mode",
                pl.percentile,
                {"units": "%", "long_name": "normal percentile of the z-score"},
            ),
            "error": (
                "n_modes",
                pl.errors,
                {"units": "mm", "long_name": "mean point distance of the reconstruction"},
            ),
        },
        coords={"mode": np.arange(1, k + 1), "n_modes": np.arange(0, k + 1)},
        attrs={
            "sample": pl.sample,
            "source": str(source),
            "model": ctx.pca_id,
            "mahalanobis": pl.mahalanobis,
            "mahalanobis_modes": pl.n_modes,
            "chi2_percentile": pl.chi2_percentile,
            "outside": "; ".join(pl.outside),
        },
    )


def cohort_metric_rows(registry, pca_id: str, metrics: dict) -> list[tuple]:
    """The patient's morphometrics beside the model cohort's (the ``metrics`` entry made from
    this model, if there is one): rows of (metric, patient, cohort min, median, max, unit)."""
    from ssm_lib.geometry.morphometrics import UNITS

    entry = next(
        (
            registry.entry("metrics", i)
            for i in registry.ids("metrics")
            if registry.entry("metrics", i).inputs.get("pca") == pca_id
        ),
        None,
    )
    if entry is None:
        return []
    ds = entry.open_dataset("data")
    rows = []
    for m in map(str, ds["metric"].values):
        v = ds["value"].sel(metric=m).values
        v = v[np.isfinite(v)]
        if len(v) and np.isfinite(metrics.get(m, np.nan)):
            rows.append((m, float(metrics[m]), v.min(), float(np.median(v)), v.max(), UNITS[m]))
    return rows


def file_digest(path) -> str:
    """SHA-256 of a file (the projection entry's id depends on what was projected)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def project_files(registry, paths, ref: str = "latest", n_modes: int | None = None, log=print):
    """``ssm project``: each mesh placed in the model ``pca/ref``; each placement written to
    the registry (stage ``project``: ``data``, ``shape`` and ``report.html``). Returns
    ``({sample: (Placement, entry id)}, {sample: reason})``: a mesh a stage refuses fails
    alone."""
    from ssm_lib.io.dataset import dense_to_dataset
    from ssm_lib.pipeline.hashing import ImportGraph
    from ssm_lib.pipeline.registry import EntryExistsError
    from ssm_lib.viz.report import placement_report

    ctx = model_context(registry, ref)
    graph = ImportGraph()
    code = graph.module_hash(__name__)
    done, failed = {}, {}
    for path in map(Path, paths):
        try:
            x, info = shape_of_mesh(path, ctx)
        except SampleError as exc:
            failed[exc.sample] = str(exc)
            log(f"refused: {exc}")
            continue
        sid = info["sample"]
        pl = place(ctx.model, x, sid, n_modes)
        params = {"file": path.name, "sha256": file_digest(path), "n_modes": pl.n_modes}
        ds = placement_dataset(pl, ctx, path)
        shape = dense_to_dataset(x[None], [sid], attrs={"model": ctx.pca_id})
        try:
            with registry.writer(
                "project", parameters=params, inputs={"pca": ctx.pca_id}, code_hash=code
            ) as w:
                w.samples, w.failed = [sid], {}
                w.write_dataset("data", ds)
                w.write_dataset("shape", shape)
                rows = cohort_metric_rows(registry, ctx.pca_id, info["metrics"])
                placement_report(pl, ctx, x, info, w.path / "report.html", rows)
            eid = w.id
        except EntryExistsError:
            from ssm_lib.pipeline.hashing import entry_id

            eid = entry_id("project", params, {"pca": ctx.pca_id}, code)
        done[sid] = (pl, eid)
        log(placement_text(pl))
        log(f"  written: {registry.entry_path('project', eid) / 'report.html'}")
    return done, failed
