"""Rendering helpers shared by the figures: one camera per cohort, off-screen pyvista panels,
matplotlib canvases, (xi, eta) plane triangles, contours and plotly surfaces."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import xarray as xr

from ssm_lib.geometry.mesh import faces_array
from ssm_lib.shape import FEATURES

#: the front view: the camera on the +y (anterior) side, a little to the left (+x) and above,
#: looking at the cohort with +z up (RAS); BACK is the opposite side
FRONT = ((0.35, 1.0, 0.3), (0.0, 0.0, 1.0))


BACK = ((-0.35, -1.0, 0.3), (0.0, 0.0, 1.0))


MEMBERSHIP_COLORS = ("#d62728", "#bdbdbd", "#1f77b4")  # -1, 0, +1


def arch_view(points, like=FRONT) -> tuple[tuple, tuple]:
    """The view along the normal of the plane that fits ``points`` (n, 3) best: the arch and
    the descending aorta lie near one plane, so this shows the arch in its plane, the "candy
    cane" of the left-anterior-oblique view. ``like``'s up (superior, in a patient's frame),
    put into the plane, is up; the side is the one that puts the lowest point (the descending
    aorta, which reaches further down than the root) on the right and so the ascending aorta
    on the left, as an LAO angiogram shows them."""
    p = np.asarray(points, float).reshape(-1, 3)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2]
    up = np.asarray(like[1], float)
    up = up - (up @ n) * n
    if np.linalg.norm(up) < 1e-6:
        up = vt[0]
    up = up / np.linalg.norm(up)
    lowest = p[np.argmin(p @ up)]
    right = np.cross(-n, up)  # the screen's right for a camera at +n looking back
    if (lowest - c) @ right < 0:
        n = -n
    return tuple(n.tolist()), tuple(up.tolist())


def opposite(view) -> tuple[tuple, tuple]:
    """The same view from the other side."""
    return tuple(-np.asarray(view[0], float)), tuple(view[1])


class FigureOutput(NamedTuple):
    """``png``: a matplotlib Figure or an RGB uint8 array (H, W, 3); ``html``: a plotly Figure."""

    png: Any
    html: Any = None


# --------------------------------------------------------------------------- helpers
def _meshes(ds: xr.Dataset, samples=None) -> dict:
    from ssm_lib.io.dataset import dataset_to_meshes

    return dataset_to_meshes(ds, samples)


def _pick(ids: Sequence[str], sample: str | None) -> str:
    if sample is None:
        return ids[0]
    if sample not in ids:
        raise KeyError(f"sample {sample!r} is not in the dataset (it has {list(ids)[:5]}...)")
    return sample


def cohort_camera(
    points: Sequence[np.ndarray], view=FRONT, view_angle: float = 30.0, margin: float = 1.02
) -> list[tuple]:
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


def render_panels(
    panels: Sequence[dict], panel_size=(500, 500), cols: int | None = None, camera=None
) -> np.ndarray:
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
    pl = pv.Plotter(
        off_screen=True,
        shape=(rows, cols),
        border=False,
        window_size=(panel_size[0] * cols, panel_size[1] * rows),
    )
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
    args = {
        "title": title,
        "color": "black",
        "vertical": False,
        "position_x": 0.2,
        "position_y": 0.03,
        "width": 0.6,
        "height": 0.06,
        "title_font_size": 14,
        "label_font_size": 12,
        "n_labels": 5,
        "fmt": "%.1f",
    }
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


def _sym_limit(values, q: float = 99.0) -> float:
    v = np.abs(np.asarray(values, float))
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else 1.0


def grid_index(
    xi: np.ndarray, eta: np.ndarray, n_xi: int | None = None, n_eta: int | None = None
) -> np.ndarray:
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
    return (
        np.c_[xi_grid, xi_grid[:, :1] + 2 * np.pi],
        np.c_[eta_grid, eta_grid[:, :1]],
        np.c_[values_grid, values_grid[:, :1]],
    )


def _dense_mesh(shape_vf: np.ndarray, faces: np.ndarray, features=FEATURES):
    """A PolyData of one dense shape (n_vertex, 4): points x, y, z; point field gsdf."""
    import pyvista as pv

    feats = list(features)
    xyz = shape_vf[:, [feats.index(c) for c in "xyz"]]
    mesh = pv.PolyData.from_regular_faces(
        np.ascontiguousarray(xyz, dtype=float), np.asarray(faces, dtype=np.int64)
    )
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


def _plotly_surface(
    mesh,
    scalars: str,
    title: str,
    colorscale="RdBu",
    cmid=None,
    cmin=None,
    cmax=None,
    lines: Sequence[tuple[np.ndarray, str]] = (),
):
    """An interactive Mesh3d of ``mesh`` coloured by the point field ``scalars``; ``lines`` are
    (points (n, 3), name) closed polylines drawn on top."""
    import plotly.graph_objects as go

    # float32 points, and 16-bit vertex indices where they fit: what a browser draws with
    # anyway, in half the page (plotly embeds arrays as typed binary of their own dtype)
    p = np.asarray(mesh.points, dtype=np.float32)
    f = faces_array(mesh).astype(np.uint16 if len(p) <= 2**16 else np.int32)
    traces = [
        go.Mesh3d(
            x=p[:, 0],
            y=p[:, 1],
            z=p[:, 2],
            i=f[:, 0],
            j=f[:, 1],
            k=f[:, 2],
            intensity=np.asarray(mesh.point_data[scalars], np.float32),
            colorscale=colorscale,
            cmid=cmid,
            cmin=cmin,
            cmax=cmax,
            colorbar={"title": {"text": scalars}},
            name=scalars,
        )
    ]
    for pts, name in lines:
        q = np.vstack([pts, pts[:1]])
        traces.append(
            go.Scatter3d(
                x=q[:, 0], y=q[:, 1], z=q[:, 2], mode="lines", name=name, line={"width": 6}
            )
        )
    fig = go.Figure(traces)
    fig.update_layout(title=title, scene={"aspectmode": "data"}, margin={"l": 0, "r": 0, "b": 0})
    return fig


def _loops_of(ds: xr.Dataset, sample: str, mesh) -> list[tuple[str, np.ndarray]]:
    """[(branch, points (n, 3))] of the sample's ostium loops (stored points, else the mesh's
    vertices)."""
    from ssm_lib.io.dataset import dataset_to_ostium_loops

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
