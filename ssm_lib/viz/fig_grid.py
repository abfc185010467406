"""The remeshed cohort: the common (xi, eta) grid (3.21), the GSDF contours in the plane (3.22) and
the remeshed rings (3.23)."""

from __future__ import annotations

import numpy as np
import xarray as xr

from ssm_lib.viz.explorer import gsdf_limit
from ssm_lib.viz.render import (
    FigureOutput,
    _bar,
    _dense_mesh,
    _image_axes,
    _mpl_figure,
    _periodic,
    _pick,
    _plane_triangles,
    cohort_camera,
    grid_index,
    render_panels,
)


# --------------------------------------------------------------------------- 3.21 to 3.23
def _dense(ds: xr.Dataset):
    from ssm_lib.io.dataset import dataset_to_dense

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

    Needs a dense dataset (stage 07/07) with ``xi``, ``eta`` coords and ``grid_faces``.
    """
    d = _dense(dense_ds)
    sid = _pick(d.sample_ids, sample)
    xi, eta = d.coords["xi"], d.coords["eta"]
    g = _grid_of(d)
    mesh = _dense_mesh(d.shape[d.sample_ids.index(sid)], d.grid_faces, d.features)
    img = render_panels(
        [
            {
                "items": [
                    (
                        mesh,
                        {
                            "color": "white",
                            "show_edges": True,
                            "edge_color": "black",
                            "line_width": 1,
                        },
                    )
                ]
            }
        ],
        (size[0] // 2, size[1]),
        camera=cohort_camera([mesh.points]),
    )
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


def fig_gsdf_contours_plane(
    dense_ds: xr.Dataset, sample: str | None = None, size=(1400, 650)
) -> FigureOutput:
    """Fig. 3.22: the remeshed GSDF of one sample in the (xi, eta) plane with its zero contour,
    and the zero contours of every sample overlaid.

    Needs a dense dataset (stage 07) with a ``gsdf`` feature and ``xi``, ``eta`` coords.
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
    for i, _s in enumerate(d.sample_ids):
        X, E, GG = _periodic(d.shape[i, :, fi][g], XI, ETA)
        ax2.contour(X, E, GG, levels=[0.0], colors=[cmap(i % 10)], linewidths=1)
    ax2.set_title(f"GSDF = 0 of all {len(d.sample_ids)} samples")
    for a in (ax, ax2):
        a.set_xlim(-np.pi, np.pi)
        a.set_xlabel("xi (rad)")
        a.set_ylabel("eta")
    fig.tight_layout()
    return FigureOutput(fig)


def fig_remeshed_rings(
    dense_ds: xr.Dataset, sample: str | None = None, size=(1200, 650)
) -> FigureOutput:
    """Fig. 3.23: the remeshed sample as rings of constant eta, coloured by eta and by xi.

    Needs a dense dataset (stage 07/07) with ``xi``, ``eta`` coords.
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
    panels = [
        {
            "items": [
                (
                    rings,
                    {
                        "scalars": name,
                        "cmap": cmap,
                        "line_width": 3,
                        "clim": clim,
                        "scalar_bar_args": _bar(name, fmt="%.2f"),
                    },
                )
            ],
            "title": f"{sid}: rings coloured by {name}",
        }
        for name, cmap, clim in (("eta", "viridis", (0, 1)), ("xi", "twilight", (-np.pi, np.pi)))
    ]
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
    fig = go.Figure(
        go.Scatter3d(
            x=p[:, 0],
            y=p[:, 1],
            z=p[:, 2],
            mode="lines",
            line={"color": np.nan_to_num(col.ravel()), "width": 4, "colorscale": "Viridis"},
        )
    )
    fig.update_layout(title=f"{sid}: remeshed rings (colour: eta)", scene={"aspectmode": "data"})
    return fig
