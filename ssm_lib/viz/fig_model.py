"""The shape model: variance (3.26), variation along the modes (3.27 to 3.31), reconstructions with
n modes (3.32, 3.33), the scores (3.34, 3.35) and the evaluation curves."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.viz.explorer import gsdf_limit, model_arrays, model_shape
from ssm_lib.viz.render import (
    FigureOutput,
    _bar,
    _dense_mesh,
    _image_axes,
    _mpl_figure,
    _periodic,
    _pick,
    _zero_contour,
    arch_view,
    cohort_camera,
    grid_index,
    render_panels,
)


# --------------------------------------------------------------------------- 3.26
def fig_variance(model_ds: xr.Dataset, size=(1400, 1000)) -> FigureOutput:
    """Fig. 3.26: per mode, the variance (mm^2), the singular values, the explained variance
    ratio (%) and its cumulative sum (%), with the 90/95/99 % lines.

    Needs the model (``explained_variance``, ``explained_variance_ratio``; ``singular_values``
    optional).
    """
    modes = np.asarray(model_ds["mode"].values)
    var = np.asarray(model_ds["explained_variance"].values, float)
    ratio = 100 * np.asarray(model_ds["explained_variance_ratio"].values, float)
    sv = (
        np.asarray(model_ds["singular_values"].values, float)
        if "singular_values" in model_ds
        else np.sqrt(var * max(int(model_ds.attrs.get("n_samples", len(var) + 1)) - 1, 1))
    )
    cum = np.cumsum(ratio)
    fig = _mpl_figure(size)
    axs = [fig.add_subplot(2, 2, i + 1) for i in range(4)]
    axs[0].bar(modes, var, color="steelblue")
    axs[0].set_ylabel("variance (mm$^2$)")
    axs[0].set_title("variance")
    axs[1].plot(modes, sv, "o-", color="darkorange")
    axs[1].set_ylabel("singular value")
    axs[1].set_title("singular values")
    axs[2].bar(modes, ratio, color="seagreen")
    axs[2].set_ylabel("explained variance (%)")
    axs[2].set_title("explained variance ratio")
    for i, r in enumerate(ratio[:3]):
        axs[2].text(modes[i], r, f"{r:.1f}%", ha="center", va="bottom", fontsize=8)
    axs[3].plot(modes, cum, "o-", color="purple")
    for lvl in (90, 95, 99):
        axs[3].axhline(lvl, color="0.6", lw=0.8, ls="--")
        k = int(np.searchsorted(cum, lvl - 1e-9)) + 1
        if k <= len(cum):
            axs[3].text(modes[0], lvl, f"{lvl}%: {k} modes", ha="left", va="bottom", fontsize=8)
    axs[3].set_ylim(0, 101)
    axs[3].set_ylabel("cumulative explained variance (%)")
    axs[3].set_title("cumulative")
    for a in axs:
        a.set_xlabel("mode")
        a.set_xticks(modes)
    fig.tight_layout()
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    h = make_subplots(
        rows=1, cols=2, subplot_titles=("explained variance ratio (%)", "cumulative (%)")
    )
    h.add_trace(go.Bar(x=modes, y=ratio, name="ratio"), 1, 1)
    h.add_trace(go.Scatter(x=modes, y=cum, name="cumulative"), 1, 2)
    h.update_layout(title="variance explained per mode")
    return FigureOutput(fig, h)


# --------------------------------------------------------------------------- 3.27 to 3.31
def mode_shapes(
    model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0)
) -> dict[tuple[int, float], np.ndarray]:
    """{(mode, sd): shape (n_vertex, 4) unweighted mm}: the mean moved along each mode."""
    k = model_ds.sizes["mode"]
    drawn = [m for m in modes if m <= k]
    a = model_arrays(model_ds, modes=max(drawn, default=0))  # once, for every shape
    out = {}
    for m in drawn:
        for s in sds:
            w = np.zeros(m)
            w[m - 1] = s
            out[(m, float(s))] = model_shape(a, w)
    return out


def mode_camera(model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0), view=None):
    """One camera for every shape of :func:`mode_shapes` (so figs 3.27 to 3.29 compare); by
    default along the normal of the mean shape's arch plane (:func:`arch_view`)."""
    shapes = mode_shapes(model_ds, modes, sds)
    if view is None:
        view = arch_view(model_ds["mean"].values[:, :3])
    return cohort_camera([s[:, :3] for s in shapes.values()], view)


def fig_mode_variation(
    model_ds: xr.Dataset, mode: int, sds=(-2.0, 0.0, 2.0), camera=None, size=(1500, 600)
) -> FigureOutput:
    """Figs. 3.27 to 3.29: the shape at -2, 0, +2 sd along ``mode`` (1-based), coloured by GSDF
    with its zero level set (the ostium contours) in black.

    Needs the model (``mean``, ``components``, ``explained_variance``, ``feature_weight``,
    ``grid_faces``). ``camera``: shared with the other modes (:func:`mode_camera`).
    """
    a = model_arrays(model_ds, modes=0)  # its faces and variances: no components
    shapes = mode_shapes(model_ds, (mode,), sds)
    if not shapes:
        raise KeyError(f"the model has no mode {mode} (it has {len(a['variance'])})")
    cam = camera or cohort_camera([s[:, :3] for s in shapes.values()])
    lim = max(gsdf_limit(s[:, 3]) for s in shapes.values())
    panels = []
    for (m, sd), s in shapes.items():
        mesh = _dense_mesh(s, a["faces"], a["features"])
        items = [
            (
                mesh,
                {
                    "scalars": "gsdf",
                    "cmap": "RdBu",
                    "clim": (-lim, lim),
                    "smooth_shading": True,
                    "show_scalar_bar": sd == sds[-1],
                    "scalar_bar_args": _bar("GSDF (mm)"),
                },
            ),
            (_zero_contour(mesh), {"color": "black"}),
        ]
        panels.append(
            {"items": items, "title": f"PC{m} {sd:+.0f} sd" if sd else f"PC{m}: mean (0 sd)"}
        )
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img)


def fig_mode_contours_plane(
    model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0), grid=None, size=(1500, 550)
) -> FigureOutput:
    """Fig. 3.30: the GSDF zero level set in the (xi, eta) plane at -2, 0, +2 sd along PC 1 to 3.

    Needs the model with ``xi(vertex)``, ``eta(vertex)`` (or ``grid`` = (xi, eta) arrays from the
    remeshed dataset).
    """
    if grid is None:
        if "xi" not in model_ds or "eta" not in model_ds:
            raise KeyError("the model has no xi/eta per vertex; pass grid=(xi, eta)")
        grid = (model_ds["xi"].values, model_ds["eta"].values)
    xi, eta = (np.asarray(v, float) for v in grid)
    g = grid_index(xi, eta)
    shapes = mode_shapes(model_ds, modes, sds)
    used = sorted({m for m, _ in shapes})
    fig = _mpl_figure(size)
    colors = {sds[0]: "tab:blue", sds[len(sds) // 2]: "black", sds[-1]: "tab:red"}
    for k, m in enumerate(used):
        ax = fig.add_subplot(1, len(used), k + 1)
        for sd in sds:
            X, E, G = _periodic(shapes[(m, float(sd))][:, 3][g], xi[g], eta[g])
            ax.contour(X, E, G, levels=[0.0], colors=[colors.get(sd, "gray")], linewidths=1.5)
            ax.plot([], [], color=colors.get(sd, "gray"), label=f"{sd:+.0f} sd")
        ax.set_xlim(-np.pi, np.pi)
        ax.set_ylim(0, 1)
        ax.set_xlabel("xi (rad)")
        ax.set_ylabel("eta")
        ax.set_title(f"PC{m}: GSDF = 0")
        ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_mode_displacement(
    model_ds: xr.Dataset, modes=(1, 2, 3), sd: float = 2.0, camera=None, size=(1500, 600)
) -> FigureOutput:
    """Fig. 3.31: on the mean shape, how far each vertex moves at ``sd`` along PC 1 to 3 (mm),
    with the mean's ostium contours.

    Needs the model.
    """
    a = model_arrays(model_ds, modes=max(modes, default=0))  # once, for every shape
    mean = model_shape(a, np.zeros(0))
    cam = camera or cohort_camera([mean[:, :3]])
    disp = {}
    for m in modes:
        if m <= len(a["variance"]):
            w = np.zeros(m)
            w[m - 1] = sd
            disp[m] = np.linalg.norm(model_shape(a, w)[:, :3] - mean[:, :3], axis=1)
    top = max(float(v.max()) for v in disp.values()) or 1.0
    panels = []
    base = _dense_mesh(mean, a["faces"], a["features"])
    zero = _zero_contour(base)
    for m, dm in disp.items():
        mesh = base.copy()
        mesh.point_data["displacement"] = dm
        panels.append(
            {
                "items": [
                    (
                        mesh,
                        {
                            "scalars": "displacement",
                            "cmap": "inferno",
                            "clim": (0, top),
                            "smooth_shading": True,
                            "show_scalar_bar": m == list(disp)[-1],
                            "scalar_bar_args": _bar("displacement (mm)"),
                        },
                    ),
                    (zero, {"color": "cyan"}),
                ],
                "title": f"PC{m}: displacement at {sd:+.0f} sd",
            }
        )
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img)


# --------------------------------------------------------------------------- 3.32 / 3.33
def _recon_shapes(recon_ds: xr.Dataset, model_ds: xr.Dataset, sample: str, ns: Sequence[int]):
    """{n: shape (n_vertex, 4)} from the stored ``reconstruction`` when it has that n, else from
    the model's scores (the same thing for a training sample)."""
    out = {}
    if "reconstruction" in recon_ds:
        r = recon_ds["reconstruction"]
        sdim = _shape_sample_dim(r)
        ndim = next(dm for dm in r.dims if dm not in (sdim, "vertex", "feature"))
        stored = [str(s) for s in r[sdim].values]
        if sample in stored:
            r = r.isel({sdim: stored.index(sample)}).transpose(ndim, "vertex", "feature")
            for i, n in enumerate(np.asarray(r[ndim].values)):
                v = np.asarray(r.values[i], float)
                if int(n) in ns and np.isfinite(v).all():
                    out[int(n)] = v
    ids = [str(s) for s in model_ds["sample"].values]
    for n in ns:
        if n not in out and sample in ids:
            sc = np.asarray(model_ds["scores"].values[ids.index(sample), :n], float)
            out[n] = model_shape(model_ds, scores=sc)
    return out


def _shape_sample_dim(r: xr.DataArray) -> str:
    """The samples of stored reconstructed shapes: ``shape_sample`` (stage 11 stores the
    shapes of its first ``shape_samples`` samples only) or ``sample``."""
    return "shape_sample" if "shape_sample" in r.dims else "sample"


def _recon_ns(recon_ds, model_ds, max_panels=3):
    if "kept_modes" in recon_ds.coords:
        ns = [int(n) for n in recon_ds["kept_modes"].values]
    elif "reconstruction" in recon_ds:
        r = recon_ds["reconstruction"]
        sdim = _shape_sample_dim(r)
        ndim = next(dm for dm in r.dims if dm not in (sdim, "vertex", "feature"))
        ns = [int(n) for n in r[ndim].values]
    else:
        k = model_ds.sizes["mode"]
        ns = sorted({1, max(1, k // 2), k})
    return ns[:max_panels]


def _error_curves(ax, recon_ds, names, ylabel):
    n = np.asarray(recon_ds["n_modes"].values)
    for name in names:
        if name not in recon_ds:
            continue
        e = recon_ds[name].transpose("sample", "n_modes").values
        med = np.median(e, axis=0)
        ax.plot(n, med, "o-", label=f"{name} (median)")
        ax.fill_between(n, e.min(axis=0), e.max(axis=0), alpha=0.2)
    ax.set_xlabel("number of modes")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def _original(sample, model_ds, aligned_ds):
    if aligned_ds is not None:
        from ssm_lib.io.dataset import dataset_to_dense

        d = dataset_to_dense(aligned_ds)
        if sample in d.sample_ids:
            return d.shape[d.sample_ids.index(sample)]
    ids = [str(s) for s in model_ds["sample"].values]
    return model_shape(model_ds, scores=np.asarray(model_ds["scores"].values[ids.index(sample)]))


def fig_reconstruction_geometry(
    recon_ds: xr.Dataset,
    model_ds: xr.Dataset,
    aligned_ds: xr.Dataset | None = None,
    sample: str | None = None,
    size=(1600, 1000),
) -> FigureOutput:
    """Fig. 3.32: one sample and its reconstructions with n modes, coloured by the distance to
    the original (mm), and the geometric errors against n over the cohort (median, min-max band).

    Needs the reconstruction dataset (``error_mean``, ``error_max``), the model (faces, scores);
    the aligned dataset gives the original (else the model with all its modes).
    """
    ids = [str(s) for s in recon_ds["sample"].values]
    sid = _pick(ids, sample)
    a = model_arrays(model_ds, modes=0)  # its faces and variances: no components
    orig = _original(sid, model_ds, aligned_ds)
    ns = _recon_ns(recon_ds, model_ds)
    recs = _recon_shapes(recon_ds, model_ds, sid, ns)
    shapes = [("original", orig, None)] + [
        (
            f"{n} mode{'s' if n > 1 else ''}",
            recs[n],
            np.linalg.norm(recs[n][:, :3] - orig[:, :3], axis=1),
        )
        for n in ns
    ]
    top = max([float(e.max()) for _, _, e in shapes if e is not None] + [1e-3])
    cam = cohort_camera([s[:, :3] for _, s, _ in shapes])
    panels = []
    for title, s, err in shapes:
        mesh = _dense_mesh(s, a["faces"], a["features"])
        if err is None:
            items = [(mesh, {"color": "lightgray", "smooth_shading": True})]
        else:
            mesh.point_data["error"] = err
            items = [
                (
                    mesh,
                    {
                        "scalars": "error",
                        "cmap": "viridis",
                        "clim": (0, top),
                        "smooth_shading": True,
                        "show_scalar_bar": title == shapes[-1][0],
                        "scalar_bar_args": _bar("distance (mm)", fmt="%.2f"),
                    },
                )
            ]
        panels.append({"items": items, "title": title})
    img = render_panels(panels, (size[0] // len(panels), size[1] * 6 // 10), camera=cam)
    fig = _mpl_figure(size)
    gs = fig.add_gridspec(2, 2, height_ratios=[1.5, 1])
    _image_axes(fig.add_subplot(gs[0, :]), img, f"{sid}: reconstruction with n modes")
    _error_curves(fig.add_subplot(gs[1, 0]), recon_ds, ["error_mean"], "mean error (mm)")
    _error_curves(fig.add_subplot(gs[1, 1]), recon_ds, ["error_max"], "max error (mm)")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_reconstruction_gsdf(
    recon_ds: xr.Dataset,
    model_ds: xr.Dataset,
    aligned_ds: xr.Dataset | None = None,
    sample: str | None = None,
    grid=None,
    size=(1600, 1000),
) -> FigureOutput:
    """Fig. 3.33: the sample's GSDF zero level set in (xi, eta), original (black) against its
    reconstructions with n modes, and the GSDF and ostium errors against n.

    Needs the reconstruction dataset (``gsdf_error``, ``ostium_error``) and the model with
    ``xi``/``eta`` per vertex (or ``grid``).
    """
    ids = [str(s) for s in recon_ds["sample"].values]
    sid = _pick(ids, sample)
    if grid is None:
        grid = (model_ds["xi"].values, model_ds["eta"].values)
    xi, eta = (np.asarray(v, float) for v in grid)
    g = grid_index(xi, eta)
    orig = _original(sid, model_ds, aligned_ds)
    ns = _recon_ns(recon_ds, model_ds)
    recs = _recon_shapes(recon_ds, model_ds, sid, ns)
    fig = _mpl_figure(size)
    gs = fig.add_gridspec(2, max(len(ns), 2), height_ratios=[1.2, 1])
    lim = gsdf_limit(orig[:, 3])
    for k, n in enumerate(ns):
        ax = fig.add_subplot(gs[0, k])
        X, E, G = _periodic(recs[n][:, 3][g], xi[g], eta[g])
        ax.contourf(X, E, G, levels=np.linspace(-lim, lim, 21), cmap="RdBu", extend="both")
        ax.contour(X, E, G, levels=[0.0], colors="tab:orange", linewidths=1.5)
        X, E, G0 = _periodic(orig[:, 3][g], xi[g], eta[g])
        ax.contour(X, E, G0, levels=[0.0], colors="black", linewidths=1, linestyles="--")
        ax.set_xlim(-np.pi, np.pi)
        ax.set_title(
            f"{sid}: {n} mode{'s' if n > 1 else ''} (orange) vs original (black, dashed)",
            fontsize=9,
        )
        ax.set_xlabel("xi (rad)")
        ax.set_ylabel("eta")
    bottom = gs[1, :].subgridspec(1, 2)
    _error_curves(fig.add_subplot(bottom[0]), recon_ds, ["gsdf_error"], "GSDF error (mm)")
    _error_curves(fig.add_subplot(bottom[1]), recon_ds, ["ostium_error"], "ostium error (mm)")
    fig.tight_layout()
    return FigureOutput(fig)


# --------------------------------------------------------------------------- 3.34 / 3.35
def fig_scores_heatmap(
    model_ds: xr.Dataset, normalised: bool = False, size=(1200, 900)
) -> FigureOutput:
    """Figs. 3.34 (raw) / 3.35 (normalised: score / sqrt(explained variance), in sd): the
    scores of every training sample on every mode.

    Needs the model (``scores``, ``explained_variance``).
    """
    sc = model_ds["scores"].transpose("sample", "mode").values.astype(float)
    ids = [str(s) for s in model_ds["sample"].values]
    modes = np.asarray(model_ds["mode"].values)
    if normalised:
        sd = np.sqrt(np.asarray(model_ds["explained_variance"].values, float))
        sc = np.divide(sc, sd, out=np.zeros_like(sc), where=sd > 0)
    label = "score (sd)" if normalised else "score"
    lim = float(np.abs(sc).max()) or 1.0
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(sc, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto", interpolation="nearest")
    ax.set_xticks(
        np.arange(len(modes)), [f"PC{m}" for m in modes], fontsize=8 if len(modes) < 30 else 5
    )
    step = max(1, len(ids) // 40)
    ax.set_yticks(np.arange(0, len(ids), step), ids[::step], fontsize=7)
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title("scores, normalised by each mode's sd" if normalised else "scores (raw)")
    fig.tight_layout()
    import plotly.graph_objects as go

    h = go.Figure(
        go.Heatmap(
            z=sc,
            x=[f"PC{m}" for m in modes],
            y=ids,
            colorscale="RdBu",
            reversescale=True,
            zmid=0,
            colorbar={"title": {"text": label}},
        )
    )
    h.update_layout(title=ax.get_title())
    return FigureOutput(fig, h)


def fig_evaluation(eval_ds: xr.Dataset, size=(1500, 500)) -> FigureOutput:
    """Model evaluation (ShapeWorks): compactness, generalization (mm), specificity (mm) against
    the number of modes. Needs the ``evaluation`` dataset (or a model carrying the curves)."""
    fig = _mpl_figure(size)
    names = [n for n in ("compactness", "generalization", "specificity") if n in eval_ds]
    if not names:
        raise KeyError("no compactness/generalization/specificity variables")
    for k, name in enumerate(names):
        da = eval_ds[name]
        dim = da.dims[0]
        ax = fig.add_subplot(1, len(names), k + 1)
        ax.plot(np.asarray(da[dim].values), np.asarray(da.values, float), "o-")
        ax.set_xlabel("number of modes")
        ax.set_ylabel(f"{name}" + (f" ({da.attrs['units']})" if "units" in da.attrs else ""))
        ax.set_title(name)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return FigureOutput(fig)


def _whole_panel(surf, slots, title: str) -> dict:
    """A render panel of a whole surface: each label in its colour (:func:`whole_colours`)."""
    from ssm_lib.viz.explorer import whole_colours

    colours = whole_colours(slots)
    items = [
        (
            surf.extract_cells(np.flatnonzero(surf.cell_data["label"] == j)),
            {"color": colours[j], "smooth_shading": True},
        )
        for j in range(len(slots) + 1)
    ]
    return {"items": items, "title": title}


def _whole_rebuilt(model_ds: xr.Dataset, recon_ds: xr.Dataset, max_samples: int):
    """(sample, rows (n_vertex, 4)) of the first ``max_samples`` training samples rebuilt from
    all the model's modes, parent rows then head-vessel rows: stage 11's stored shapes where it
    stored them (``reconstruction`` and ``vessel_reconstruction``), else from the model's
    scores (:meth:`ShapeModel.inverse_transform`), exactly."""
    if "vessel_reconstruction" in recon_ds:
        most = recon_ds["kept_modes"].values.max()
        sdim = _shape_sample_dim(recon_ds["reconstruction"])
        parent = recon_ds["reconstruction"].sel(kept_modes=most)
        parent = parent.transpose(sdim, "vertex", "feature").values
        vessels = recon_ds["vessel_reconstruction"].sel(kept_modes=most)
        vessels = vessels.transpose(sdim, "vessel_row", "feature").values
        for i, sid in enumerate(recon_ds[sdim].values[:max_samples]):
            yield str(sid), np.vstack([parent[i], vessels[i]])
        return
    from ssm_lib.shape.model import ShapeModel

    scores = model_ds["scores"].transpose("sample", "mode").values[:max_samples]
    shapes = ShapeModel.from_dataset(model_ds).inverse_transform(scores)
    yield from zip((str(s) for s in model_ds["sample"].values[:max_samples]), shapes)


def fig_whole_reconstructions(
    model_ds: xr.Dataset,
    recon_ds: xr.Dataset,
    whole_ds: xr.Dataset | None = None,
    max_samples: int = 16,
    cols: int = 4,
    size=(1600, 1600),
) -> FigureOutput:
    """Each training sample's whole surface (parent and head vessels, one surface) rebuilt from
    all the model's modes (:func:`_whole_rebuilt`), the first ``max_samples``; with stage
    11's ``whole`` dataset each title
    gives the mean and 95th-percentile distance (mm) to the sample's own input."""
    import json

    from ssm_lib.shape.generate import whole_mesh

    slots = json.loads(model_ds.attrs.get("vessel_slots", "[]"))
    if not slots or "row_block" not in model_ds.coords or "weight" not in model_ds:
        raise KeyError("the model has no head vessels (pca vessels=none)")
    n_xi, k = int(model_ds.attrs["n_xi"]), int(model_ds.attrs["vessel_k"])
    faces = model_ds["grid_faces"].values
    n_parent = int((np.asarray(model_ds["row_block"].values).astype(str) == "parent").sum())
    panels, meshes = [], []
    for sid, values in _whole_rebuilt(model_ds, recon_ds, max_samples):
        surf = whole_mesh(values, faces, n_xi, n_parent, slots, k)
        meshes.append(np.asarray(surf.points))
        title = str(sid)
        if whole_ds is not None and sid in whole_ds["sample"].values:
            w = whole_ds.sel(sample=sid)
            title += f": {float(w['surface_mean']):.2f} / {float(w['surface_p95']):.1f} mm"
        panels.append(_whole_panel(surf, slots, title))
    if not panels:
        raise KeyError("no training sample to draw")
    rows = -(-len(panels) // cols)
    img = render_panels(
        panels, (size[0] // cols, size[1] // max(1, rows)), cols=cols, camera=cohort_camera(meshes)
    )
    return FigureOutput(img)


def fig_whole_modes(
    model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0), camera=None, size=(1500, 1500)
) -> FigureOutput:
    """The whole aorta (the parent with its head vessels, one surface; beside Figs. 3.27 to
    3.29) along PC 1 to 3 at -2, 0, +2 sd: one row per mode, the parent grey and each vessel in
    its colour. Needs a whole-aorta model (vessel rows, ``vessel_slots``)."""
    import json

    from ssm_lib.shape.generate import whole_mesh
    from ssm_lib.shape.model import ShapeModel

    slots = json.loads(model_ds.attrs.get("vessel_slots", "[]"))
    if not slots:
        raise KeyError("the model has no head vessels (pca vessels=none)")
    model = ShapeModel.from_dataset(model_ds)
    modes = [m for m in modes if m <= model.n_components_]
    n_xi = int(model_ds.attrs["n_xi"])
    faces = model_ds["grid_faces"].values
    k = int(model_ds.attrs["vessel_k"])
    panels, meshes = [], []
    for m in modes:
        for sd in sds:
            w = np.zeros(m)
            w[m - 1] = sd
            values = model.generate(w)
            surf = whole_mesh(values, faces, n_xi, model.n_parent_, slots, k)
            meshes.append(np.asarray(surf.points))
            panels.append(
                _whole_panel(surf, slots, f"PC{m} {sd:+.0f} sd" if sd else f"PC{m}: mean")
            )
    cam = camera or cohort_camera(meshes)
    cols = len(sds)
    img = render_panels(
        panels, (size[0] // cols, size[1] // max(1, len(modes))), cols=cols, camera=cam
    )
    return FigureOutput(img)


def stability_figure(stab: xr.Dataset, path=None):
    """The ``pca`` entry's ``stability``: each mode's angle to its full-data direction in the
    bootstrap refits (median, whisker to the 90th percentile) and in the leave-one-out refits
    (median, whisker to the largest); each mode's variance share against the broken stick and
    the parallel analysis' 95th percentile. Written to ``path`` (PNG), or the matplotlib figure
    when ``path`` is None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = stab["mode"].values
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4))
    for name, hi, dx, colour, label in (
        ("bootstrap_angle_median", "bootstrap_angle_p90", -0.12, "#1f77b4", "bootstrap"),
        ("loo_angle_median", "loo_angle_max", 0.12, "#d62728", "leave-one-out"),
    ):
        med, top = stab[name].values, stab[hi].values
        a.errorbar(
            modes + dx,
            med,
            yerr=[np.zeros_like(med), top - med],
            fmt="o",
            color=colour,
            capsize=3,
            label=f"{label} (median, whisker to {'p90' if 'p90' in hi else 'max'})",
        )
    a.set_ylim(0, 90)
    a.set_xticks(modes)
    a.set_xlabel("mode")
    a.set_ylabel("angle to the full-data mode (deg)")
    a.set_title(f"stability (B = {stab.attrs.get('n_bootstrap', '?')})")
    a.legend(fontsize=8)
    b.bar(modes, 100 * stab["explained_variance_ratio"].values, color="#9e9e9e", label="explained")
    b.plot(modes, 100 * stab["broken_stick"].values, "o-", color="#1f77b4", label="broken stick")
    b.plot(
        modes,
        100 * stab["parallel_p95"].values,
        "s--",
        color="#ff7f0e",
        label="parallel analysis (95th pct)",
    )
    b.set_xticks(modes)
    b.set_xlabel("mode")
    b.set_ylabel("% of the variance")
    b.set_title(
        f"worth interpreting: {stab.attrs.get('n_broken_stick')} (broken stick), "
        f"{stab.attrs.get('n_parallel')} (parallel analysis)"
    )
    b.legend(fontsize=8)
    fig.tight_layout()
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def correlation_heatmap(corr: xr.Dataset, path=None):
    """The metric-by-mode correlation (the metrics stage's ``correlation``) as an annotated
    heatmap: written to ``path`` (PNG), or the matplotlib figure when ``path`` is None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = corr["r"].values
    metrics = [str(m) for m in corr["metric"].values]
    fig, ax = plt.subplots(figsize=(9, 9))  # the figures stage's declared 900 x 900 px
    im = ax.imshow(np.nan_to_num(r), cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    for i in range(r.shape[0]):
        for j in range(r.shape[1]):
            if np.isfinite(r[i, j]):
                ax.text(
                    j,
                    i,
                    f"{r[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if abs(r[i, j]) > 0.6 else "black",
                )
    ax.set_xticks(range(r.shape[1]), [f"PC {m}" for m in corr["mode"].values])
    ax.set_yticks(
        range(len(metrics)), [f"{m} (n={n})" for m, n in zip(metrics, corr["n"].values)], fontsize=8
    )
    fig.colorbar(im, ax=ax, label="Pearson r")
    ax.set_title("morphometrics against the modes' scores")
    fig.tight_layout()
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
