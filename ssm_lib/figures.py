"""The thesis's figures (stage 11) from registry datasets: PNG for a paper, HTML to explore.

Each ``fig_*`` function is pure: datasets in, a :class:`FigureOutput` out (a matplotlib Figure or an
RGB image array for the PNG, and optionally a plotly Figure for the HTML). :func:`write_figures` is
the edge that saves them and returns one record per figure; :func:`write_index` writes the page that
shows them with the registry entries each came from.

Inputs (xarray Datasets, keyed by stage name in ``write_figures``):

- ``parameterize`` / ``branches`` / ``scale`` / ``gsdf``: ragged per-sample meshes
  (:func:`ssm_lib.dataset.dataset_to_meshes`) with point fields ``xi``, ``eta`` (and ``patch``);
  ``gsdf`` adds ``gdf``, ``membership``, ``gsdf``; ostium loops
  (:func:`ssm_lib.dataset.dataset_to_ostium_loops`) in ``branches`` (or a later mesh stage).
- ``remesh`` / ``align``: dense ``shape(sample, vertex, feature)`` with ``xi``, ``eta`` coords,
  ``grid_faces`` and ``n_xi``, ``n_eta`` attrs (:func:`ssm_lib.dataset.dataset_to_dense`).
- ``pca``: the model (``mean``, ``components``, ``explained_variance``, ``scores``, ...).
- ``evaluation``: ``compactness``, ``generalization``, ``specificity`` over ``n_modes``.
- ``reconstruct``: ``error_mean``, ``error_max``, ``gsdf_error``, ``ostium_error`` over
  (sample, n_modes), optionally ``reconstruction(sample, n, vertex, feature)``.

3-D views are rendered off-screen with pyvista, with one camera per cohort (computed from the
bounds of every sample shown) so samples can be compared; 2-D plots use matplotlib's Agg canvas.
All lengths are mm.
"""

from __future__ import annotations

import html as _html
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import xarray as xr

from ssm_lib.explorer import gsdf_limit, model_arrays, model_shape

__all__ = [
    "FIGURES",
    "FigureOutput",
    "FigureSpec",
    "centerline_length",
    "cohort_camera",
    "fig_evaluation",
    "fig_field_plane",
    "fig_field_surface",
    "fig_grid",
    "fig_gsdf_contours_plane",
    "fig_mode_contours_plane",
    "fig_mode_displacement",
    "fig_mode_variation",
    "fig_ostium_loops",
    "fig_parametric_plane",
    "fig_parametric_surface",
    "fig_reconstruction_geometry",
    "fig_reconstruction_gsdf",
    "fig_remeshed_rings",
    "fig_scaling",
    "fig_scores_heatmap",
    "fig_variance",
    "grid_index",
    "render_panels",
    "write_figures",
    "write_index",
]

FEATURES = ("x", "y", "z", "gsdf")
#: the front view: the camera on the +y (anterior) side, a little to the left (+x) and above,
#: looking at the cohort with +z up (RAS); BACK is the opposite side
FRONT = ((0.35, 1.0, 0.3), (0.0, 0.0, 1.0))
BACK = ((-0.35, -1.0, 0.3), (0.0, 0.0, 1.0))
MEMBERSHIP_COLORS = ("#d62728", "#bdbdbd", "#1f77b4")  # -1, 0, +1


class FigureOutput(NamedTuple):
    """``png``: a matplotlib Figure or an RGB uint8 array (H, W, 3); ``html``: a plotly Figure."""

    png: Any
    html: Any = None


# --------------------------------------------------------------------------- helpers
def _meshes(ds: xr.Dataset, samples=None) -> dict:
    from ssm_lib.dataset import dataset_to_meshes

    return dataset_to_meshes(ds, samples)


def _pick(ids: Sequence[str], sample: str | None) -> str:
    if sample is None:
        return ids[0]
    if sample not in ids:
        raise KeyError(f"sample {sample!r} is not in the dataset (it has {list(ids)[:5]}...)")
    return sample


def cohort_camera(points: Sequence[np.ndarray], view=FRONT, view_angle: float = 30.0,
                  margin: float = 1.02) -> list[tuple]:
    """One pyvista camera position ``[position, focal_point, view_up]`` that frames every sample.

    Parameters
    ----------
    points : sequence of ndarray of shape (n_i, 3), mm
        All the samples that will be shown with this camera.
    view : ((dx, dy, dz), (ux, uy, uz))
        Direction from the focal point towards the camera, and the up vector.
    view_angle : float
        The renderer's vertical view angle in degrees (pyvista's default is 30).

    The focal point is the centre of the union of the bounding boxes and the distance fits the
    sphere around that box, so each sample is drawn at the same place and scale in every panel.
    """
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in points])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = (lo + hi) / 2
    radius = max(np.linalg.norm(hi - lo) / 2, 1e-6)
    d = np.asarray(view[0], float)
    d /= np.linalg.norm(d)
    dist = margin * radius / np.sin(np.radians(view_angle) / 2)
    return [tuple(center + dist * d), tuple(center), tuple(np.asarray(view[1], float))]


def render_panels(panels: Sequence[dict], panel_size=(500, 500), cols: int | None = None,
                  camera=None) -> np.ndarray:
    """Render 3-D panels off-screen into one RGB image of shape (rows*h, cols*w, 3).

    ``panels``: dicts with ``items`` (list of ``(pyvista mesh, add_mesh kwargs)``), an optional
    ``title`` and an optional ``camera`` (else the shared ``camera``; else pyvista's reset).
    Empty meshes are skipped (an empty contour is not an error).
    """
    import pyvista as pv

    pv.OFF_SCREEN = True
    n = len(panels)
    cols = max(1, min(cols or n, n))
    rows = (n + cols - 1) // cols
    pl = pv.Plotter(off_screen=True, shape=(rows, cols), border=False,
                    window_size=(panel_size[0] * cols, panel_size[1] * rows))
    pl.set_background("white")
    try:
        for k, panel in enumerate(panels):
            pl.subplot(k // cols, k % cols)
            for mesh, kw in panel.get("items", []):
                if mesh is None or mesh.n_points == 0:
                    continue
                pl.add_mesh(mesh, **kw)
            if panel.get("title"):
                pl.add_text(panel["title"], font_size=11, position="upper_edge", color="black")
            cam = panel.get("camera", camera)
            if cam is not None:
                pl.camera_position = cam
                pl.camera.view_angle = 30.0
            else:
                pl.reset_camera()
        img = pl.screenshot(return_img=True)
    finally:
        pl.close()
    return np.asarray(img)[..., :3].copy()


def _bar(title: str, **kw) -> dict:
    args = {"title": title, "color": "black", "vertical": False, "position_x": 0.2,
            "position_y": 0.03, "width": 0.6, "height": 0.06, "title_font_size": 14,
            "label_font_size": 12, "n_labels": 5, "fmt": "%.1f"}
    args.update(kw)
    return args


def _mpl_figure(size_px):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_px[0] / 100, size_px[1] / 100), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _image_axes(ax, img, title=""):
    ax.imshow(img, interpolation="lanczos")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=10)


def _plane_triangles(xi: np.ndarray, eta: np.ndarray, faces: np.ndarray):
    """(matplotlib Triangulation in (xi, eta), source vertex of each of its points).

    Triangles that wrap across the seam xi = +-pi get copies of their corners with xi < 0 moved
    by +2 pi, so the plane is covered up to xi = pi; index point values with the second array.
    """
    from matplotlib.tri import Triangulation

    xi, eta, faces = np.asarray(xi, float), np.asarray(eta, float), np.asarray(faces)
    wrap = np.ptp(xi[faces], axis=1) > np.pi
    src = np.arange(len(xi))
    tris = faces[~wrap]
    if wrap.any():
        fw = faces[wrap]
        moved = np.unique(fw[xi[fw] < 0])
        new = len(xi) + np.arange(len(moved))
        remap = dict(zip(moved.tolist(), new.tolist()))
        fw = np.vectorize(lambda v: remap.get(v, v) if xi[v] < 0 else v)(fw)
        xi = np.r_[xi, xi[moved] + 2 * np.pi]
        eta = np.r_[eta, eta[moved]]
        src = np.r_[src, moved]
        tris = np.vstack([tris, fw])
    return Triangulation(xi, eta, tris), src


def _faces(mesh) -> np.ndarray:
    return np.asarray(mesh.faces).reshape(-1, 4)[:, 1:]


def _sym_limit(values, q: float = 99.0) -> float:
    v = np.abs(np.asarray(values, float))
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else 1.0


def grid_index(xi: np.ndarray, eta: np.ndarray, n_xi: int | None = None,
               n_eta: int | None = None) -> np.ndarray:
    """Vertex indices of a tensor (xi, eta) grid as an int array of shape (n_eta, n_xi), rows
    of increasing eta, columns of increasing xi (whatever the vertex order).

    Raises ValueError if the vertices are not a tensor grid.
    """
    xi, eta = np.asarray(xi, float), np.asarray(eta, float)
    if n_xi is None or n_eta is None:
        n_eta = len(np.unique(np.round(eta, 9)))
        n_xi = len(xi) // max(n_eta, 1)
    if n_xi * n_eta != len(xi):
        raise ValueError(f"{len(xi)} vertices are not a {n_xi} x {n_eta} (xi, eta) grid")
    order = np.lexsort((xi, eta)).reshape(n_eta, n_xi)
    e = eta[order]
    if np.ptp(e, axis=1).max() > 1e-6 * max(1.0, np.ptp(eta)):
        raise ValueError("the vertices' eta is not constant along grid rows: not a tensor grid")
    return order


def _periodic(values_grid: np.ndarray, xi_grid: np.ndarray, eta_grid: np.ndarray):
    """Append the first column at xi + 2 pi so contours close across the seam."""
    return (np.c_[xi_grid, xi_grid[:, :1] + 2 * np.pi], np.c_[eta_grid, eta_grid[:, :1]],
            np.c_[values_grid, values_grid[:, :1]])


def _dense_mesh(shape_vf: np.ndarray, faces: np.ndarray, features=FEATURES):
    """A PolyData of one dense shape (n_vertex, 4): points x, y, z; point field gsdf."""
    import pyvista as pv

    feats = list(features)
    xyz = shape_vf[:, [feats.index(c) for c in "xyz"]]
    mesh = pv.PolyData.from_regular_faces(np.ascontiguousarray(xyz, dtype=float),
                                          np.asarray(faces, dtype=np.int64))
    if "gsdf" in feats:
        mesh.point_data["gsdf"] = np.asarray(shape_vf[:, feats.index("gsdf")], float)
    return mesh


def _zero_contour(mesh, scalars: str = "gsdf", tube: bool = True):
    """The zero level set of a point field as lines, or as thin tubes (visible on top of the
    surface they lie on) of radius 0.3 % of the mesh's diagonal."""
    if scalars not in mesh.point_data:
        return None
    lines = mesh.contour([0.0], scalars=scalars)
    if not tube or lines.n_points == 0:
        return lines
    return lines.tube(radius=0.003 * mesh.length, n_sides=8)


def _plotly_surface(mesh, scalars: str, title: str, colorscale="RdBu", cmid=None,
                    cmin=None, cmax=None, lines: Sequence[tuple[np.ndarray, str]] = ()):
    """An interactive Mesh3d of ``mesh`` coloured by the point field ``scalars``; ``lines`` are
    (points (n, 3), name) closed polylines drawn on top."""
    import plotly.graph_objects as go

    p = np.asarray(mesh.points)
    f = _faces(mesh)
    traces = [go.Mesh3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
                        intensity=np.asarray(mesh.point_data[scalars], float),
                        colorscale=colorscale, cmid=cmid, cmin=cmin, cmax=cmax,
                        colorbar={"title": {"text": scalars}}, name=scalars)]
    for pts, name in lines:
        q = np.vstack([pts, pts[:1]])
        traces.append(go.Scatter3d(x=q[:, 0], y=q[:, 1], z=q[:, 2], mode="lines", name=name,
                                   line={"width": 6}))
    fig = go.Figure(traces)
    fig.update_layout(title=title, scene={"aspectmode": "data"}, margin={"l": 0, "r": 0, "b": 0})
    return fig


def _loops_of(ds: xr.Dataset, sample: str, mesh) -> list[tuple[str, np.ndarray]]:
    """[(branch, points (n, 3))] of the sample's ostium loops (stored points, else the mesh's
    vertices)."""
    from ssm_lib.dataset import dataset_to_ostium_loops

    if "loop_vertex" not in ds:
        return []
    out = []
    for lp in dataset_to_ostium_loops(ds):
        if lp.sample != sample:
            continue
        pts = lp.points if lp.points is not None else np.asarray(mesh.points)[lp.vertices]
        out.append((lp.branch, np.asarray(pts, float)))
    return out


def _polyline(points: np.ndarray, closed: bool = True, radius: float | None = None):
    """A polyline through ``points`` (n, 3); as a tube of that radius (mm) if given."""
    import pyvista as pv

    n = len(points)
    idx = list(range(n)) + ([0] if closed else [])
    line = pv.PolyData(np.asarray(points, float), lines=np.asarray([len(idx)] + idx))
    return line.tube(radius=radius, n_sides=8) if radius else line


BRANCH_COLORS = ("crimson", "darkorange", "forestgreen", "purple", "saddlebrown")


# --------------------------------------------------------------------------- 3.4 / 3.5
def fig_parametric_surface(meshes_ds: xr.Dataset, sample: str | None = None,
                           size=(1200, 1000)) -> FigureOutput:
    """Fig. 3.4: xi and eta on the surface of one sample, front and back views.

    Needs a ragged mesh dataset with point fields ``xi``, ``eta`` (stage 02 or later).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    cams = [cohort_camera([mesh.points], v) for v in (FRONT, BACK)]
    panels = []
    for name, cmap, clim in (("xi", "twilight", (-np.pi, np.pi)), ("eta", "viridis", (0, 1))):
        for cam, view in zip(cams, ("front", "back")):
            panels.append({"items": [(mesh, {"scalars": name, "cmap": cmap, "clim": clim,
                                                 "show_scalar_bar": view == "back",
                                                 "scalar_bar_args": _bar(name, fmt="%.2f")})],
                           "title": f"{sid}: {name} ({view})", "camera": cam})
    img = render_panels(panels, (size[0] // 2, size[1] // 2), cols=2)
    return FigureOutput(img, _plotly_surface(mesh, "xi", f"{sid}: xi on the surface",
                                             colorscale="Twilight"))


def fig_parametric_plane(meshes_ds: xr.Dataset, sample: str | None = None,
                         size=(1400, 700)) -> FigureOutput:
    """Fig. 3.5: the sample's mesh in the (xi, eta) plane (triangles coloured by ``patch`` if
    present, else by z), with its ostium loops if the dataset has them.

    Needs a ragged mesh dataset with ``xi``, ``eta``; ``patch`` and loops are optional.
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    tri, src = _plane_triangles(xi, eta, _faces(mesh))
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 1, 1)
    if "patch" in mesh.point_data:
        lab = np.asarray(mesh.point_data["patch"], float)[src]
        fc = np.median(lab[tri.triangles], axis=1)
        pc = ax.tripcolor(tri, facecolors=fc, cmap="Pastel1", edgecolors="0.35", linewidth=0.2,
                          vmin=0, vmax=8)
        label = "patch"
    else:
        pc = ax.tripcolor(tri, np.asarray(mesh.points)[src, 2], cmap="viridis", edgecolors="0.35",
                          linewidth=0.2)
        label = "z (mm)"
    fig.colorbar(pc, ax=ax, label=label)
    for k, (branch, uv) in enumerate(_loop_params(meshes_ds, sid, mesh)):
        ax.plot(*uv.T, "-", color=BRANCH_COLORS[k % 5], lw=2, label=branch)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right")
    _plane_axes(ax, f"{sid}: the parent mesh in the (xi, eta) plane")
    return FigureOutput(fig)


def _plane_axes(ax, title: str) -> None:
    """The (xi, eta) strip's limits, labels and title."""
    ax.set_xlim(-np.pi, np.pi)
    ax.set_ylim(0, 1)
    ax.set_xlabel("xi (rad)")
    ax.set_ylabel("eta")
    ax.set_title(title)


def _loop_params(ds, sid, mesh):
    """[(branch, (xi, eta) array (n+1, 2) closed)] with xi unwrapped around the loop."""
    from ssm_lib.dataset import dataset_to_ostium_loops

    if "loop_vertex" not in ds or "xi" not in mesh.point_data:
        return []
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    out = []
    for lp in dataset_to_ostium_loops(ds):
        if lp.sample == sid:
            v = np.r_[lp.vertices, lp.vertices[:1]]
            out.append((lp.branch, np.c_[np.unwrap(xi[v]), eta[v]]))
    return out


# --------------------------------------------------------------------------- 3.9
def fig_ostium_loops(meshes_ds: xr.Dataset, samples: Sequence[str] | None = None,
                     max_samples: int = 4, size=(1600, 600)) -> FigureOutput:
    """Fig. 3.9: the ostium loops on the parent of up to ``max_samples`` samples, one camera.

    Needs a ragged mesh dataset with ostium loops (stage 03 ``branches`` or later).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    chosen = list(samples) if samples is not None else ids[:max_samples]
    meshes = _meshes(meshes_ds, chosen)
    # Each sample centred on itself (real meshes come in their scanner frames, far apart); the
    # camera's direction and scale stay the same for all.
    shift = {sid: np.asarray(m.center, float) for sid, m in meshes.items()}
    loops_of = {sid: [(b, p - shift[sid]) for b, p in _loops_of(meshes_ds, sid, meshes[sid])]
                for sid in chosen}
    meshes = {sid: m.translate(-shift[sid], inplace=False) for sid, m in meshes.items()}
    cam = cohort_camera([m.points for m in meshes.values()], FRONT)
    panels, html = [], None
    for sid in chosen:
        loops = loops_of[sid]
        items = [(meshes[sid], {"color": "lightgray", "smooth_shading": True})]
        for k, (_, pts) in enumerate(loops):
            items.append((_polyline(pts, radius=0.004 * meshes[sid].length),
                          {"color": BRANCH_COLORS[k % 5]}))
        names = ", ".join(b for b, _ in loops)
        panels.append({"items": items, "title": f"{sid}\n{names}"})
        if html is None:
            mesh = meshes[sid].copy()
            mesh.point_data["z"] = mesh.points[:, 2]
            html = _plotly_surface(mesh, "z", f"{sid}: ostium loops on the parent",
                                   colorscale="Greys", lines=[(p, b) for b, p in loops])
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img, html)


# --------------------------------------------------------------------------- 3.10
def centerline_length(mesh, n_bins: int = 40) -> tuple[float, np.ndarray]:
    """Estimate a tube's centerline from the centroids of its points binned by ``eta``.

    Returns (length mm, centroids (n, 3)). The summed centroid-to-centroid length is divided by
    the eta range the centroids span, because eta is arc length / length (uniform speed).
    A stage's own ``centerline_length`` variable, when it has one, should be preferred.
    """
    p = np.asarray(mesh.points, float)
    eta = np.asarray(mesh.point_data["eta"], float)
    b = np.clip((eta * n_bins).astype(int), 0, n_bins - 1)
    keep = [k for k in range(n_bins) if np.any(b == k)]
    cen = np.array([p[b == k].mean(axis=0) for k in keep])
    e = np.array([eta[b == k].mean() for k in keep])
    span = e[-1] - e[0]
    seg = np.linalg.norm(np.diff(cen, axis=0), axis=1).sum()
    return float(seg * (np.ptp(eta) / span if span > 0 else 1.0)), cen


def _lengths(ds: xr.Dataset) -> tuple[list[str], np.ndarray, list[np.ndarray]]:
    ids = [str(s) for s in ds["sample"].values]
    meshes = _meshes(ds)
    est = [centerline_length(meshes[s]) for s in ids]
    if "centerline_length" in ds and ds["centerline_length"].dims == ("sample",):
        lengths = np.asarray(ds["centerline_length"].values, float)
    else:
        lengths = np.array([e[0] for e in est])
    return ids, lengths, [e[1] for e in est]


def fig_scaling(before_ds: xr.Dataset, after_ds: xr.Dataset, size=(1500, 600)) -> FigureOutput:
    """Fig. 3.10: centerline lengths before and after scaling, and the centerlines overlaid
    (projected on the x-z plane) before and after.

    Needs two ragged mesh datasets with ``eta`` (before: stage 02/03; after: stage 04). The length
    is the dataset's ``centerline_length(sample)`` if present, else :func:`centerline_length`.
    """
    ids_b, len_b, cl_b = _lengths(before_ds)
    ids_a, len_a, cl_a = _lengths(after_ds)
    idx = {s: i for i, s in enumerate(ids_a)}
    common = [s for s in ids_b if s in idx]
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 3, 1)
    x = np.arange(len(common))
    ax.bar(x - 0.2, [len_b[ids_b.index(s)] for s in common], 0.4, label="before")
    ax.bar(x + 0.2, [len_a[idx[s]] for s in common], 0.4, label="after")
    ax.set_xticks(x, common, rotation=60, fontsize=7)
    ax.set_ylabel("centerline length (mm)")
    ax.legend()
    ax.set_title("centerline length")
    for k, (cls, title) in enumerate(((cl_b, "before scaling"), (cl_a, "after scaling"))):
        ax = fig.add_subplot(1, 3, 2 + k)
        for c in cls:
            ax.plot(c[:, 0], c[:, 2], lw=1.2)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_title(f"centerlines {title}")
    fig.tight_layout()
    return FigureOutput(fig)


# --------------------------------------------------------------------------- GDF/membership/GSDF
_FIELD_STYLE = {
    "gdf": {"cmap": "magma_r", "label": "GDF (mm)"},
    "gsdf": {"cmap": "RdBu", "label": "GSDF (mm)"},
    "membership": {"cmap": list(MEMBERSHIP_COLORS), "label": "membership (-1, 0, +1)"},
}


def _field_kwargs(name: str, values) -> dict:
    st = _FIELD_STYLE[name]
    if name == "gsdf":
        lim = gsdf_limit(values)
        return {"scalars": name, "cmap": st["cmap"], "clim": (-lim, lim)}
    if name == "membership":
        return {"scalars": name, "cmap": st["cmap"], "clim": (-1.5, 1.5), "n_colors": 3}
    return {"scalars": name, "cmap": st["cmap"], "clim": (0, _sym_limit(values))}


def fig_field_surface(meshes_ds: xr.Dataset, field_name: str, sample: str | None = None,
                      size=(1200, 600)) -> FigureOutput:
    """Figs. 3.14 / 3.17 / 3.19: ``gdf``, ``membership`` or ``gsdf`` on one sample's surface,
    front and back, with the GSDF zero level set (the ostium boundaries) in black.

    Needs the stage-05 ragged mesh dataset (point field ``field_name``; ``gsdf`` for the contour).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    if field_name not in mesh.point_data:
        raise KeyError(f"sample {sid!r} has no point field {field_name!r}")
    vals = np.asarray(mesh.point_data[field_name])
    kw = _field_kwargs(field_name, vals)
    zero = _zero_contour(mesh)
    panels = []
    for view, name in ((FRONT, "front"), (BACK, "back")):
        items = [(mesh, dict(kw, show_scalar_bar=name == "back", smooth_shading=True,
                             scalar_bar_args=_bar(_FIELD_STYLE[field_name]["label"])))]
        items.append((zero, {"color": "black"}))
        panels.append({"items": items, "title": f"{sid}: {field_name} ({name})",
                       "camera": cohort_camera([mesh.points], view)})
    img = render_panels(panels, (size[0] // 2, size[1]))
    scale = "RdBu" if field_name == "gsdf" else ("Magma_r" if field_name == "gdf"
                                                 else [[0, MEMBERSHIP_COLORS[0]],
                                                       [0.5, MEMBERSHIP_COLORS[1]],
                                                       [1, MEMBERSHIP_COLORS[2]]])
    clim = kw.get("clim", (None, None)) if field_name == "gsdf" else (None, None)
    html = _plotly_surface(mesh, field_name, f"{sid}: {field_name} on the surface",
                           colorscale=scale, cmin=clim[0], cmax=clim[1])
    return FigureOutput(img, html)


def fig_field_plane(meshes_ds: xr.Dataset, field_name: str, sample: str | None = None,
                    size=(1400, 700)) -> FigureOutput:
    """Figs. 3.15 / 3.18 / 3.20: the same field in the (xi, eta) plane, with the GSDF zero level
    set (and the ostium loops, dashed, when the dataset has them).

    Needs the stage-05 ragged mesh dataset (``xi``, ``eta``, ``field_name``).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    tri, src = _plane_triangles(xi, eta, _faces(mesh))
    vals = np.asarray(mesh.point_data[field_name], float)[src]
    kw = _field_kwargs(field_name, vals)
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 1, 1)
    if field_name == "membership":
        from matplotlib.colors import ListedColormap

        fc = np.median(vals[tri.triangles], axis=1)  # the majority of the three labels
        pc = ax.tripcolor(tri, facecolors=fc, cmap=ListedColormap(MEMBERSHIP_COLORS),
                          vmin=-1.5, vmax=1.5)
        cb = fig.colorbar(pc, ax=ax, ticks=[-1, 0, 1])
    else:
        pc = ax.tripcolor(tri, vals, shading="gouraud", cmap=kw["cmap"], vmin=kw["clim"][0],
                          vmax=kw["clim"][1])
        cb = fig.colorbar(pc, ax=ax)
    cb.set_label(_FIELD_STYLE[field_name]["label"])
    if "gsdf" in mesh.point_data:
        ax.tricontour(tri, np.asarray(mesh.point_data["gsdf"], float)[src], levels=[0.0],
                      colors="black", linewidths=1.5)
    for branch, uv in _loop_params(meshes_ds, sid, mesh):
        ax.plot(*uv.T, "--", color="white", lw=1)
        ax.text(uv[:, 0].mean(), uv[:, 1].max() + 0.01, branch, ha="center", fontsize=8)
    _plane_axes(ax, f"{sid}: {field_name} in the (xi, eta) plane (black: GSDF = 0)")
    return FigureOutput(fig)


# --------------------------------------------------------------------------- 3.21 to 3.23
def _dense(ds: xr.Dataset):
    from ssm_lib.dataset import dataset_to_dense

    d = dataset_to_dense(ds)
    for c in ("xi", "eta"):
        if c not in d.coords:
            raise KeyError(f"the dense dataset has no {c!r} coordinate")
    if d.grid_faces is None:
        raise KeyError("the dense dataset has no grid_faces")
    return d


def _grid_of(d) -> np.ndarray:
    return grid_index(d.coords["xi"], d.coords["eta"], d.attrs.get("n_xi"), d.attrs.get("n_eta"))


def fig_grid(dense_ds: xr.Dataset, sample: str | None = None, size=(1400, 650)) -> FigureOutput:
    """Fig. 3.21: the common remeshing grid in the (xi, eta) plane and on one remeshed sample.

    Needs a dense dataset (stage 06/07) with ``xi``, ``eta`` coords and ``grid_faces``.
    """
    d = _dense(dense_ds)
    sid = _pick(d.sample_ids, sample)
    xi, eta = d.coords["xi"], d.coords["eta"]
    g = _grid_of(d)
    mesh = _dense_mesh(d.shape[d.sample_ids.index(sid)], d.grid_faces, d.features)
    img = render_panels([{"items": [(mesh, {"color": "white", "show_edges": True,
                                                "edge_color": "black", "line_width": 1})]}],
                        (size[0] // 2, size[1]), camera=cohort_camera([mesh.points]))
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 2, 1)
    ax.triplot(_plane_triangles(xi, eta, d.grid_faces)[0], color="0.3", lw=0.4)
    ax.plot(xi, eta, ".", ms=2, color="black")
    ax.set_xlabel("xi (rad)")
    ax.set_ylabel("eta")
    ax.set_title(f"grid: {g.shape[1]} (xi) x {g.shape[0]} (eta) = {len(xi)} vertices")
    _image_axes(fig.add_subplot(1, 2, 2), img, f"{sid} remeshed")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_gsdf_contours_plane(dense_ds: xr.Dataset, sample: str | None = None,
                            size=(1400, 650)) -> FigureOutput:
    """Fig. 3.22: the remeshed GSDF of one sample in the (xi, eta) plane with its zero contour,
    and the zero contours of every sample overlaid.

    Needs a dense dataset (stage 06) with a ``gsdf`` feature and ``xi``, ``eta`` coords.
    """
    d = _dense(dense_ds)
    sid = _pick(d.sample_ids, sample)
    g = _grid_of(d)
    fi = d.features.index("gsdf")
    XI, ETA = d.coords["xi"][g], d.coords["eta"][g]
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 2, 1)
    G = d.shape[d.sample_ids.index(sid), :, fi][g]
    lim = gsdf_limit(G)
    X, E, GG = _periodic(G, XI, ETA)
    cf = ax.contourf(X, E, GG, levels=np.linspace(-lim, lim, 21), cmap="RdBu", extend="both")
    ax.contour(X, E, GG, levels=[0.0], colors="black", linewidths=1.5)
    fig.colorbar(cf, ax=ax, label="GSDF (mm)")
    ax.set_title(f"{sid}: remeshed GSDF (black: 0)")
    ax2 = fig.add_subplot(1, 2, 2)
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    for i, s in enumerate(d.sample_ids):
        X, E, GG = _periodic(d.shape[i, :, fi][g], XI, ETA)
        ax2.contour(X, E, GG, levels=[0.0], colors=[cmap(i % 10)], linewidths=1)
    ax2.set_title(f"GSDF = 0 of all {len(d.sample_ids)} samples")
    for a in (ax, ax2):
        a.set_xlim(-np.pi, np.pi)
        a.set_xlabel("xi (rad)")
        a.set_ylabel("eta")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_remeshed_rings(dense_ds: xr.Dataset, sample: str | None = None,
                       size=(1200, 650)) -> FigureOutput:
    """Fig. 3.23: the remeshed sample as rings of constant eta, coloured by eta and by xi.

    Needs a dense dataset (stage 06/07) with ``xi``, ``eta`` coords.
    """
    import pyvista as pv

    d = _dense(dense_ds)
    sid = _pick(d.sample_ids, sample)
    g = _grid_of(d)
    s = d.shape[d.sample_ids.index(sid)]
    xyz = s[:, [d.features.index(c) for c in "xyz"]]
    _n_eta, n_xi = g.shape
    lines = np.concatenate([[n_xi + 1, *row, row[0]] for row in g])
    rings = pv.PolyData(np.ascontiguousarray(xyz, float), lines=lines)
    rings.point_data["xi"] = d.coords["xi"]
    rings.point_data["eta"] = d.coords["eta"]
    cam = cohort_camera([xyz])
    panels = [{"items": [(rings, {"scalars": name, "cmap": cmap, "line_width": 3, "clim": clim,
                                      "scalar_bar_args": _bar(name, fmt="%.2f")})],
               "title": f"{sid}: rings coloured by {name}"}
              for name, cmap, clim in (("eta", "viridis", (0, 1)),
                                       ("xi", "twilight", (-np.pi, np.pi)))]
    img = render_panels(panels, (size[0] // 2, size[1]), camera=cam)
    return FigureOutput(img, _plotly_rings(xyz, g, d.coords["eta"], sid))


def _plotly_rings(xyz, g, eta, sid):
    import plotly.graph_objects as go

    idx = np.c_[g, g[:, :1]]
    pts = np.full((idx.shape[0], idx.shape[1] + 1, 3), np.nan)
    pts[:, :-1] = xyz[idx]
    col = np.full(pts.shape[:2], np.nan)
    col[:, :-1] = eta[idx]
    p = pts.reshape(-1, 3)
    fig = go.Figure(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines",
                                 line={"color": np.nan_to_num(col.ravel()), "width": 4,
                                       "colorscale": "Viridis"}))
    fig.update_layout(title=f"{sid}: remeshed rings (colour: eta)", scene={"aspectmode": "data"})
    return fig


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
    sv = (np.asarray(model_ds["singular_values"].values, float) if "singular_values" in model_ds
          else np.sqrt(var * max(int(model_ds.attrs.get("n_samples", len(var) + 1)) - 1, 1)))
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
            axs[3].text(modes[0], lvl, f"{lvl}%: {k} modes", ha="left", va="bottom",
                        fontsize=8)
    axs[3].set_ylim(0, 101)
    axs[3].set_ylabel("cumulative explained variance (%)")
    axs[3].set_title("cumulative")
    for a in axs:
        a.set_xlabel("mode")
        a.set_xticks(modes)
    fig.tight_layout()
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    h = make_subplots(rows=1, cols=2, subplot_titles=("explained variance ratio (%)",
                                                      "cumulative (%)"))
    h.add_trace(go.Bar(x=modes, y=ratio, name="ratio"), 1, 1)
    h.add_trace(go.Scatter(x=modes, y=cum, name="cumulative"), 1, 2)
    h.update_layout(title="variance explained per mode")
    return FigureOutput(fig, h)


# --------------------------------------------------------------------------- 3.27 to 3.31
def mode_shapes(model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0)
                ) -> dict[tuple[int, float], np.ndarray]:
    """{(mode, sd): shape (n_vertex, 4) unweighted mm}: the mean moved along each mode."""
    k = model_ds.sizes["mode"]
    out = {}
    for m in modes:
        if m > k:
            continue
        for s in sds:
            w = np.zeros(m)
            w[m - 1] = s
            out[(m, float(s))] = model_shape(model_ds, w)
    return out


def mode_camera(model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0), view=FRONT):
    """One camera for every shape of :func:`mode_shapes` (so figs 3.27 to 3.29 compare)."""
    shapes = mode_shapes(model_ds, modes, sds)
    return cohort_camera([s[:, :3] for s in shapes.values()], view)


def fig_mode_variation(model_ds: xr.Dataset, mode: int, sds=(-2.0, 0.0, 2.0), camera=None,
                       size=(1500, 600)) -> FigureOutput:
    """Figs. 3.27 to 3.29: the shape at -2, 0, +2 sd along ``mode`` (1-based), coloured by GSDF
    with its zero level set (the ostium contours) in black.

    Needs the model (``mean``, ``components``, ``explained_variance``, ``feature_weight``,
    ``grid_faces``). ``camera``: shared with the other modes (:func:`mode_camera`).
    """
    a = model_arrays(model_ds)
    shapes = mode_shapes(model_ds, (mode,), sds)
    if not shapes:
        raise KeyError(f"the model has no mode {mode} (it has {len(a['variance'])})")
    cam = camera or cohort_camera([s[:, :3] for s in shapes.values()])
    lim = max(gsdf_limit(s[:, 3]) for s in shapes.values())
    panels = []
    for (m, sd), s in shapes.items():
        mesh = _dense_mesh(s, a["faces"], a["features"])
        items = [(mesh, {"scalars": "gsdf", "cmap": "RdBu", "clim": (-lim, lim),
                         "smooth_shading": True,
                             "show_scalar_bar": sd == sds[-1],
                             "scalar_bar_args": _bar("GSDF (mm)")}),
                 (_zero_contour(mesh), {"color": "black"})]
        panels.append({"items": items,
                       "title": f"PC{m} {sd:+.0f} sd" if sd else f"PC{m}: mean (0 sd)"})
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img)


def fig_mode_contours_plane(model_ds: xr.Dataset, modes=(1, 2, 3), sds=(-2.0, 0.0, 2.0),
                            grid=None, size=(1500, 550)) -> FigureOutput:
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


def fig_mode_displacement(model_ds: xr.Dataset, modes=(1, 2, 3), sd: float = 2.0, camera=None,
                          size=(1500, 600)) -> FigureOutput:
    """Fig. 3.31: on the mean shape, how far each vertex moves at ``sd`` along PC 1 to 3 (mm),
    with the mean's ostium contours.

    Needs the model.
    """
    a = model_arrays(model_ds)
    mean = model_shape(model_ds, np.zeros(0))
    cam = camera or cohort_camera([mean[:, :3]])
    disp = {}
    for m in modes:
        if m <= len(a["variance"]):
            w = np.zeros(m)
            w[m - 1] = sd
            disp[m] = np.linalg.norm(model_shape(model_ds, w)[:, :3] - mean[:, :3], axis=1)
    top = max(float(v.max()) for v in disp.values()) or 1.0
    panels = []
    base = _dense_mesh(mean, a["faces"], a["features"])
    zero = _zero_contour(base)
    for m, dm in disp.items():
        mesh = base.copy()
        mesh.point_data["displacement"] = dm
        panels.append({"items": [(mesh, {"scalars": "displacement", "cmap": "inferno",
                                             "clim": (0, top), "smooth_shading": True,
                                             "show_scalar_bar": m == list(disp)[-1],
                                             "scalar_bar_args": _bar("displacement (mm)")}),
                                 (zero, {"color": "cyan"})],
                       "title": f"PC{m}: displacement at {sd:+.0f} sd"})
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img)


# --------------------------------------------------------------------------- 3.32 / 3.33
def _recon_shapes(recon_ds: xr.Dataset, model_ds: xr.Dataset, sample: str, ns: Sequence[int]):
    """{n: shape (n_vertex, 4)} from the stored ``reconstruction`` when it has that n, else from
    the model's scores (the same thing for a training sample)."""
    out = {}
    if "reconstruction" in recon_ds:
        r = recon_ds["reconstruction"]
        ndim = next(dm for dm in r.dims if dm not in ("sample", "vertex", "feature"))
        r = r.sel(sample=sample).transpose(ndim, "vertex", "feature")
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


def _recon_ns(recon_ds, model_ds, max_panels=3):
    if "reconstruction" in recon_ds:
        r = recon_ds["reconstruction"]
        ndim = next(dm for dm in r.dims if dm not in ("sample", "vertex", "feature"))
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
        from ssm_lib.dataset import dataset_to_dense

        d = dataset_to_dense(aligned_ds)
        if sample in d.sample_ids:
            return d.shape[d.sample_ids.index(sample)]
    ids = [str(s) for s in model_ds["sample"].values]
    return model_shape(model_ds, scores=np.asarray(model_ds["scores"].values[ids.index(sample)]))


def fig_reconstruction_geometry(recon_ds: xr.Dataset, model_ds: xr.Dataset,
                                aligned_ds: xr.Dataset | None = None, sample: str | None = None,
                                size=(1600, 1000)) -> FigureOutput:
    """Fig. 3.32: one sample and its reconstructions with n modes, coloured by the distance to
    the original (mm), and the geometric errors against n over the cohort (median, min-max band).

    Needs the reconstruction dataset (``error_mean``, ``error_max``), the model (faces, scores);
    the aligned dataset gives the original (else the model with all its modes).
    """
    ids = [str(s) for s in recon_ds["sample"].values]
    sid = _pick(ids, sample)
    a = model_arrays(model_ds)
    orig = _original(sid, model_ds, aligned_ds)
    ns = _recon_ns(recon_ds, model_ds)
    recs = _recon_shapes(recon_ds, model_ds, sid, ns)
    shapes = [("original", orig, None)] + [
        (f"{n} mode{'s' if n > 1 else ''}", recs[n],
         np.linalg.norm(recs[n][:, :3] - orig[:, :3], axis=1))
        for n in ns]
    top = max([float(e.max()) for _, _, e in shapes if e is not None] + [1e-3])
    cam = cohort_camera([s[:, :3] for _, s, _ in shapes])
    panels = []
    for title, s, err in shapes:
        mesh = _dense_mesh(s, a["faces"], a["features"])
        if err is None:
            items = [(mesh, {"color": "lightgray", "smooth_shading": True})]
        else:
            mesh.point_data["error"] = err
            items = [(mesh, {"scalars": "error", "cmap": "viridis", "clim": (0, top),
                                 "smooth_shading": True, "show_scalar_bar": title == shapes[-1][0],
                                 "scalar_bar_args": _bar("distance (mm)", fmt="%.2f")})]
        panels.append({"items": items, "title": title})
    img = render_panels(panels, (size[0] // len(panels), size[1] * 6 // 10), camera=cam)
    fig = _mpl_figure(size)
    gs = fig.add_gridspec(2, 2, height_ratios=[1.5, 1])
    _image_axes(fig.add_subplot(gs[0, :]), img, f"{sid}: reconstruction with n modes")
    _error_curves(fig.add_subplot(gs[1, 0]), recon_ds, ["error_mean"], "mean error (mm)")
    _error_curves(fig.add_subplot(gs[1, 1]), recon_ds, ["error_max"], "max error (mm)")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_reconstruction_gsdf(recon_ds: xr.Dataset, model_ds: xr.Dataset,
                            aligned_ds: xr.Dataset | None = None, sample: str | None = None,
                            grid=None, size=(1600, 1000)) -> FigureOutput:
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
        ax.set_title(f"{sid}: {n} mode{'s' if n > 1 else ''} (orange) vs original (black, "
                     "dashed)", fontsize=9)
        ax.set_xlabel("xi (rad)")
        ax.set_ylabel("eta")
    bottom = gs[1, :].subgridspec(1, 2)
    _error_curves(fig.add_subplot(bottom[0]), recon_ds, ["gsdf_error"], "GSDF error (mm)")
    _error_curves(fig.add_subplot(bottom[1]), recon_ds, ["ostium_error"], "ostium error (mm)")
    fig.tight_layout()
    return FigureOutput(fig)


# --------------------------------------------------------------------------- 3.34 / 3.35
def fig_scores_heatmap(model_ds: xr.Dataset, normalised: bool = False,
                       size=(1200, 900)) -> FigureOutput:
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
    im = ax.imshow(sc, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto",
                   interpolation="nearest")
    ax.set_xticks(np.arange(len(modes)), [f"PC{m}" for m in modes],
                  fontsize=8 if len(modes) < 30 else 5)
    step = max(1, len(ids) // 40)
    ax.set_yticks(np.arange(0, len(ids), step), ids[::step], fontsize=7)
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title("scores, normalised by each mode's sd" if normalised else "scores (raw)")
    fig.tight_layout()
    import plotly.graph_objects as go

    h = go.Figure(go.Heatmap(z=sc, x=[f"PC{m}" for m in modes], y=ids, colorscale="RdBu",
                             reversescale=True, zmid=0, colorbar={"title": {"text": label}}))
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


# --------------------------------------------------------------------------- the figure table
@dataclass(frozen=True)
class FigureSpec:
    """One figure: its id (thesis numbering), title, declared PNG size (w, h) px, the inputs it
    needs (each a tuple of alternative input names, the first present is used), the point fields
    or variables each used input must have, and the builder ``build(datasets, context)``."""

    id: str
    title: str
    size: tuple[int, int]
    needs: tuple[tuple[str, ...], ...]
    build: Callable[[list, dict], FigureOutput]
    requires: tuple[tuple[str, ...], ...] = ()
    optional: tuple[str, ...] = field(default=())


MESH_STAGES = ("parameterize", "branches", "scale", "gsdf")
LOOP_STAGES = ("branches", "scale", "gsdf")
DENSE_STAGES = ("remesh", "align")


def _mode_cam(ctx, model_ds):
    if "mode_camera" not in ctx:
        ctx["mode_camera"] = mode_camera(model_ds)
    return ctx["mode_camera"]


def _grid_from(ctx, model_ds):
    if "xi" in model_ds and "eta" in model_ds:
        return None
    for name in DENSE_STAGES:
        ds = ctx["inputs"].get(name)
        if ds is not None and "xi" in ds.coords and "eta" in ds.coords:
            return (ds["xi"].values, ds["eta"].values)
    raise KeyError("neither the model nor a remeshed dataset has xi/eta per vertex")


def _spec_list() -> list[FigureSpec]:
    S = FigureSpec
    sample = lambda c: c.get("sample")
    specs = [
        S("fig3_4", "Parametric coordinates xi and eta on the surface", (1200, 1000),
          (MESH_STAGES,), lambda d, c: fig_parametric_surface(d[0], sample(c), (1200, 1000)),
          (("xi", "eta"),)),
        S("fig3_5", "The parent mesh in the (xi, eta) plane", (1400, 700), (MESH_STAGES,),
          lambda d, c: fig_parametric_plane(d[0], sample(c), (1400, 700)), (("xi", "eta"),)),
        S("fig3_9", "Ostium loops on the parent", (1600, 600), (LOOP_STAGES,),
          lambda d, c: fig_ostium_loops(d[0], size=(1600, 600)), (("loop_vertex",),)),
        S("fig3_10", "Scaling: centerline lengths before and after, centerlines overlaid",
          (1500, 600), (("branches", "parameterize"), ("scale",)),
          lambda d, c: fig_scaling(d[0], d[1], (1500, 600)), (("eta",), ("eta",))),
    ]
    for fid_s, fid_p, name, what in (("fig3_14", "fig3_15", "gdf", "GDF"),
                                     ("fig3_17", "fig3_18", "membership", "Membership"),
                                     ("fig3_19", "fig3_20", "gsdf", "GSDF")):
        specs.append(S(fid_s, f"{what} on the surface", (1200, 600), (("gsdf",),),
                       lambda d, c, n=name: fig_field_surface(d[0], n, sample(c), (1200, 600)),
                       ((name,),)))
        specs.append(S(fid_p, f"{what} in the (xi, eta) plane", (1400, 700), (("gsdf",),),
                       lambda d, c, n=name: fig_field_plane(d[0], n, sample(c), (1400, 700)),
                       ((name, "xi", "eta"),)))
    specs += [
        S("fig3_21", "The remeshing grid", (1400, 650), (DENSE_STAGES,),
          lambda d, c: fig_grid(d[0], sample(c), (1400, 650)), (("shape", "grid_faces"),)),
        S("fig3_22", "Remeshed GSDF contours in the (xi, eta) plane", (1400, 650),
          (("remesh", "align"),),
          lambda d, c: fig_gsdf_contours_plane(d[0], sample(c), (1400, 650)), (("shape",),)),
        S("fig3_23", "Remeshed rings coloured by eta and xi", (1200, 650), (DENSE_STAGES,),
          lambda d, c: fig_remeshed_rings(d[0], sample(c), (1200, 650)), (("shape",),)),
        S("fig3_26", "Variance, explained variance ratio and cumulative against modes",
          (1400, 1000), (("pca",),), lambda d, c: fig_variance(d[0], (1400, 1000)),
          (("explained_variance", "explained_variance_ratio"),)),
    ]
    for m, fid in ((1, "fig3_27"), (2, "fig3_28"), (3, "fig3_29")):
        specs.append(S(fid, f"Shape along PC{m} at -2, 0, +2 sd (black: GSDF = 0)", (1500, 600),
                       (("pca",),),
                       lambda d, c, m=m: fig_mode_variation(d[0], m,
                                                            camera=_mode_cam(c, d[0]),
                                                            size=(1500, 600)),
                       (("mean", "components", "grid_faces"),)))
    specs += [
        S("fig3_30", "GSDF zero level set in (xi, eta) along PC 1 to 3", (1500, 550),
          (("pca",),),
          lambda d, c: fig_mode_contours_plane(d[0], grid=_grid_from(c, d[0]),
                                               size=(1500, 550)),
          (("mean", "components"),)),
        S("fig3_31", "Displacement along PC 1 to 3 at +2 sd on the mean shape", (1500, 600),
          (("pca",),),
          lambda d, c: fig_mode_displacement(d[0], camera=_mode_cam(c, d[0]), size=(1500, 600)),
          (("mean", "components", "grid_faces"),)),
        S("fig3_32", "Reconstruction with n modes: geometry", (1600, 1000),
          (("reconstruct",), ("pca",)),
          lambda d, c: fig_reconstruction_geometry(d[0], d[1], c["inputs"].get("align"),
                                                   sample(c), (1600, 1000)),
          (("error_mean", "error_max"), ("scores", "grid_faces")), ("align",)),
        S("fig3_33", "Reconstruction with n modes: GSDF", (1600, 1000),
          (("reconstruct",), ("pca",)),
          lambda d, c: fig_reconstruction_gsdf(d[0], d[1], c["inputs"].get("align"),
                                               sample(c), _grid_from(c, d[1]), (1600, 1000)),
          (("gsdf_error", "ostium_error"), ("scores",)), ("align",)),
        S("fig3_34", "Scores of every sample on every mode (raw)", (1200, 900), (("pca",),),
          lambda d, c: fig_scores_heatmap(d[0], False, (1200, 900)), (("scores",),)),
        S("fig3_35", "Scores normalised by each mode's standard deviation", (1200, 900),
          (("pca",),), lambda d, c: fig_scores_heatmap(d[0], True, (1200, 900)),
          (("scores", "explained_variance"),)),
        S("evaluation", "Compactness, generalization and specificity", (1500, 500),
          (("evaluation", "pca"),), lambda d, c: fig_evaluation(d[0], (1500, 500)),
          (("compactness",),)),
    ]
    return specs


#: every figure write_figures makes, in order
FIGURES: tuple[FigureSpec, ...] = tuple(_spec_list())


def _has(ds: xr.Dataset, names: Sequence[str]) -> bool:
    return all(n in ds.variables or n in ds.coords for n in names)


def _resolve(spec: FigureSpec, inputs: Mapping[str, Any]):
    """(names used, datasets) or (None, reason)."""
    used, dss = [], []
    for k, alts in enumerate(spec.needs):
        req = spec.requires[k] if k < len(spec.requires) else ()
        found = [a for a in alts if inputs.get(a) is not None]
        ok = [a for a in found if _has(inputs[a], req)]
        if not ok:
            if found:
                return None, (f"input {found[0]!r} has no {', '.join(req)} "
                              f"(needs one of {', '.join(alts)} with them)")
            return None, f"no {' or '.join(repr(a) for a in alts)} input"
        used.append(ok[0])
        dss.append(inputs[ok[0]])
    return used, dss


def _save_png(obj, path: Path) -> tuple[int, int]:
    if isinstance(obj, np.ndarray):
        from PIL import Image

        Image.fromarray(np.ascontiguousarray(obj, dtype=np.uint8)).save(path)
        return obj.shape[1], obj.shape[0]
    obj.savefig(path, dpi=100, facecolor="white")
    w, h = obj.get_size_inches() * 100
    return round(w), round(h)


def write_figures(inputs: Mapping[str, xr.Dataset | None], out_dir: str | os.PathLike,
                  entry_ids: Mapping[str, str] | None = None, *, figures: Sequence[str] | None
                  = None, html: bool = True, sample: str | None = None) -> list[dict]:
    """Make every figure that the inputs allow; write ``<id>.png`` (+ ``<id>.html``) in out_dir.

    Parameters
    ----------
    inputs : dict of input name -> xarray.Dataset or None
        Names as in the module docstring (stage names, plus ``evaluation``). A missing (or None)
        input skips the figures that need it, with a note in the record.
    out_dir : path
        Created if needed; the HTML figures share one ``plotly.min.js`` there.
    entry_ids : dict of input name -> registry entry id, optional
        Recorded in each record (and shown by :func:`write_index`).
    figures : sequence of figure ids, optional
        Only these (default: all of :data:`FIGURES`).
    html : bool
        Also write the interactive plotly HTML where the figure has one.
    sample : str, optional
        The sample shown by single-sample figures (default: each dataset's first).

    Returns
    -------
    list of dict
        One per figure: ``id``, ``title``, ``files`` (names relative to out_dir), ``size``
        [w, h] px declared, ``inputs`` (names used), ``entries`` {name: id}, ``skipped`` (the
        reason, or "" when it was made).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ids = dict(entry_ids or {})
    ctx: dict[str, Any] = {"inputs": dict(inputs), "sample": sample}
    records = []
    wanted = set(figures) if figures is not None else None
    for spec in FIGURES:
        if wanted is not None and spec.id not in wanted:
            continue
        rec = {"id": spec.id, "title": spec.title, "files": [], "size": list(spec.size),
               "inputs": [], "entries": {}, "skipped": ""}
        used, dss = _resolve(spec, inputs)
        if used is None:
            rec["skipped"] = dss
            records.append(rec)
            continue
        used += [o for o in spec.optional if inputs.get(o) is not None]
        rec["inputs"] = used
        rec["entries"] = {u: ids[u] for u in used if u in ids}
        try:
            res = spec.build(dss, ctx)
        except (KeyError, ValueError) as e:
            rec["skipped"] = f"could not be made: {e}"
            records.append(rec)
            continue
        png = out / f"{spec.id}.png"
        w, h = _save_png(res.png, png)
        if [w, h] != rec["size"]:
            rec["size_written"] = [w, h]
        rec["files"].append(png.name)
        if html and res.html is not None:
            hp = out / f"{spec.id}.html"
            res.html.write_html(str(hp), include_plotlyjs="directory", full_html=True)
            rec["files"].append(hp.name)
        records.append(rec)
    return records


def write_index(records: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike,
                title: str = "Aorta SSM: figures") -> Path:
    """Write ``index.html`` in out_dir: every figure (image + link to its HTML) with the registry
    entries it came from, and the figures that were skipped with the reason."""
    e = _html.escape
    made = [r for r in records if not r.get("skipped")]
    skipped = [r for r in records if r.get("skipped")]
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{e(title)}</title>",
             ("<style>body{font-family:sans-serif;margin:2em;max-width:1700px}"
             "figure{margin:2em 0;border-top:1px solid #ccc;padding-top:1em}"
             "img{max-width:100%;border:1px solid #eee}.src{color:#555;font-size:90%}"
             "</style></head><body>"), f"<h1>{e(title)}</h1>",
             f"<p>{len(made)} figures made, {len(skipped)} skipped.</p>"]
    if skipped:
        parts.append("<h2>Skipped</h2><ul id='skipped'>")
        parts += [f"<li><b>{e(r['id'])}</b> {e(r['title'])}: {e(r['skipped'])}</li>"
                  for r in skipped]
        parts.append("</ul>")
    for r in made:
        src = ", ".join(f"{e(k)} <code>{e(str(r['entries'].get(k, 'no entry id')))}</code>"
                        for k in r["inputs"])
        parts.append(f"<figure id='{e(r['id'])}'><h2>{e(r['id'])}: {e(r['title'])}</h2>")
        for f in r["files"]:
            if f.endswith(".png"):
                parts.append(f"<a href='{e(f)}'><img src='{e(f)}' alt='{e(r['title'])}' "
                             f"width='{r['size'][0]}'></a>")
            else:
                parts.append(f"<p><a href='{e(f)}'>interactive version ({e(f)})</a></p>")
        parts.append(f"<figcaption class='src'>{r['size'][0]} x {r['size'][1]} px; from: "
                     f"{src}</figcaption></figure>")
    parts.append("</body></html>")
    path = Path(out_dir) / "index.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


#: which datasets of which stage's entry each figure input is (input name -> (stage, dataset))
ENTRY_INPUTS = {
    "parameterize": ("parameterize", "data"), "branches": ("scale", "data"),
    "scale": ("scale", "data"), "gsdf": ("gsdf", "data"), "remesh": ("remesh", "data"),
    "align": ("align", "data"), "pca": ("pca", "data"), "evaluation": ("pca", "evaluation"),
    "reconstruct": ("reconstruct", "data"),
}


def figures_from_entries(entries: Mapping[str, Any], out_dir, **kw) -> tuple[list[dict], Path]:
    """Every figure from registry entries (``{stage: Entry}``; a missing stage skips its
    figures), written to ``out_dir`` with its index page: (records, index path). The figures
    come from the entries' datasets only; nothing is recomputed."""
    inputs, ids = {}, {}
    for name, (stage, dataset) in ENTRY_INPUTS.items():
        entry = entries.get(stage)
        if entry is None or dataset not in entry.datasets():
            continue
        ds = entry.open_dataset(dataset)
        if name == "branches":  # the loops ride with the scaled meshes
            loops = entry.open_dataset("loops")
            ds = xr.merge([ds, loops], compat="override", combine_attrs="override")
        inputs[name] = ds
        ids[name] = f"{entry.key.stage}/{entry.key.id}"
    records = write_figures(inputs, out_dir, ids, **kw)
    return records, write_index(records, out_dir)


def figures_from_registry(registry, out_dir, ref: str = "latest") -> tuple[list[dict], Path]:
    """:func:`figures_from_entries` for the ``ref`` entry of every stage that has one."""
    entries = {}
    for stage in {s for s, _ in ENTRY_INPUTS.values()}:
        if registry.get_ref(stage, ref) is not None:
            entries[stage] = registry.entry(stage, ref)
    return figures_from_entries(entries, out_dir)
