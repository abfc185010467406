"""The per-sample figures: (xi, eta) on the surface and in the plane (3.4, 3.5), the ostium loops
(3.9), the scaling (3.10), and GDF, membership and GSDF on the surface and in the plane (3.14 to 3.20)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.geometry.centerline import mesh_centerline_length
from ssm_lib.geometry.mesh import faces_array
from ssm_lib.viz.explorer import gsdf_limit
from ssm_lib.viz.render import (
    BRANCH_COLORS,
    MEMBERSHIP_COLORS,
    FigureOutput,
    _bar,
    _loops_of,
    _meshes,
    _mpl_figure,
    _pick,
    _plane_triangles,
    _plotly_surface,
    _polyline,
    _sym_limit,
    _zero_contour,
    arch_view,
    cohort_camera,
    opposite,
    render_panels,
)


# --------------------------------------------------------------------------- 3.4 / 3.5
def fig_parametric_surface(
    meshes_ds: xr.Dataset, sample: str | None = None, size=(1200, 1000)
) -> FigureOutput:
    """Fig. 3.4: xi and eta on the surface of one sample, front and back views.

    Needs a ragged mesh dataset with point fields ``xi``, ``eta`` (stage 02 or later).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    view = arch_view(mesh.points)
    cams = [cohort_camera([mesh.points], v) for v in (view, opposite(view))]
    panels = []
    for name, cmap, clim in (("xi", "twilight", (-np.pi, np.pi)), ("eta", "viridis", (0, 1))):
        for cam, view in zip(cams, ("front", "back")):
            panels.append(
                {
                    "items": [
                        (
                            mesh,
                            {
                                "scalars": name,
                                "cmap": cmap,
                                "clim": clim,
                                "show_scalar_bar": view == "back",
                                "scalar_bar_args": _bar(name, fmt="%.2f"),
                            },
                        )
                    ],
                    "title": f"{sid}: {name} ({view})",
                    "camera": cam,
                }
            )
    img = render_panels(panels, (size[0] // 2, size[1] // 2), cols=2)
    return FigureOutput(
        img, _plotly_surface(mesh, "xi", f"{sid}: xi on the surface", colorscale="Twilight")
    )


#: edges are drawn where a triangle spans at least this many pixels (fewer make a grey moire,
#: not a mesh: the demo's parents have 70,000 triangles, 4 px each in the 1,400 x 700 figure)
EDGE_PIXELS = 12.0


def fig_parametric_plane(
    meshes_ds: xr.Dataset, sample: str | None = None, size=(1400, 700)
) -> FigureOutput:
    """Fig. 3.5: the sample's mesh in the (xi, eta) plane (triangles coloured by ``patch`` if
    present, else by z), with its ostium loops if the dataset has them. The triangles' edges
    are drawn where they can be seen (:data:`EDGE_PIXELS`): on the whole strip when the mesh is
    coarse enough, else in an inset that magnifies the strip round the ostia (or its middle)
    until they can.

    Needs a ragged mesh dataset with ``xi``, ``eta``; ``patch`` and loops are optional.
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    tri, src = _plane_triangles(xi, eta, faces_array(mesh))
    fig = _mpl_figure(size)
    main, bar, side = [0.06, 0.1, 0.6, 0.8], [0.675, 0.1, 0.012, 0.8], [0.75, 0.1, 0.23, 0.8]
    ax, cax = fig.add_axes(main), fig.add_axes(bar)
    if "patch" in mesh.point_data:
        lab = np.asarray(mesh.point_data["patch"], float)[src]
        colour = {"facecolors": np.median(lab[tri.triangles], axis=1), "cmap": "Pastel1"}
        colour |= {"vmin": 0, "vmax": 8}
        label = "patch"
    else:
        colour = {"C": np.asarray(mesh.points)[src, 2], "cmap": "viridis"}
        label = "z (mm)"
    loops = _loop_params(meshes_ds, sid, mesh)
    sx, sy = main[2] * size[0] / (2 * np.pi), main[3] * size[1]  # pixels per rad, per eta
    px = np.sqrt(2 * sx * 2 * np.pi * sy / max(len(tri.triangles), 1))  # a triangle's width
    edges = {"edgecolors": "0.35", "linewidth": 0.2}
    pc = ax.tripcolor(tri, **colour, **(edges if px >= EDGE_PIXELS else {}))
    fig.colorbar(pc, cax=cax, label=label)
    _plot_loops(ax, loops)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right")
    _plane_axes(ax, f"{sid}: the parent mesh in the (xi, eta) plane")
    if px < EDGE_PIXELS:
        zoom = EDGE_PIXELS / px
        cx, cy = _inset_centre(tri, loops, colour.get("facecolors"))
        w, h = side[2] * size[0] / (sx * zoom), side[3] * size[1] / (sy * zoom)
        inset = fig.add_axes(side)
        near, part = _within(tri, colour, (cx - w, cx + w), (cy - h, cy + h))  # and round it
        inset.tripcolor(near, **part, **edges)
        _plot_loops(inset, loops)
        inset.set_xlim(cx - w / 2, cx + w / 2)
        inset.set_ylim(cy - h / 2, cy + h / 2)
        inset.set_title(f"the triangles, x{zoom:.1f}", fontsize=10)
        inset.set_xlabel("xi (rad)")
        ax.indicate_inset_zoom(inset, edgecolor="0.2")
    return FigureOutput(fig)


def _within(tri, colour: dict, xs, ys):
    """(the triangles of ``tri`` with a corner within the box ``xs`` x ``ys``, ``colour`` for
    them): an inset draws those only, not all of them clipped."""
    from matplotlib.tri import Triangulation

    x, y = tri.x[tri.triangles], tri.y[tri.triangles]
    keep = ((x >= xs[0]) & (x <= xs[1]) & (y >= ys[0]) & (y <= ys[1])).any(axis=1)
    part = dict(colour)
    if "facecolors" in part:
        part["facecolors"] = np.asarray(part["facecolors"])[keep]
    return Triangulation(tri.x, tri.y, tri.triangles[keep]), part


def _inset_centre(tri, loops, patches) -> tuple[float, float]:
    """Where Fig. 3.5's inset looks: the ostium loops' centre, else the centre of the triangles
    of the patches other than the commonest (the filled holes), else the strip's middle."""
    if loops:
        return tuple(np.vstack([u for _, u in loops]).mean(axis=0))
    if patches is not None:
        values, counts = np.unique(patches, return_counts=True)
        other = patches != values[np.argmax(counts)]
        if other.any():
            corners = tri.triangles[other].ravel()
            return float(np.mean(tri.x[corners])), float(np.mean(tri.y[corners]))
    return 0.0, 0.5


def _plot_loops(ax, loops) -> None:
    for k, (branch, uv) in enumerate(loops):
        ax.plot(*uv.T, "-", color=BRANCH_COLORS[k % 5], lw=2, label=branch)


def _plane_axes(ax, title: str) -> None:
    """The (xi, eta) strip's limits, labels and title."""
    ax.set_xlim(-np.pi, np.pi)
    ax.set_ylim(0, 1)
    ax.set_xlabel("xi (rad)")
    ax.set_ylabel("eta")
    ax.set_title(title)


def _loop_params(ds, sid, mesh):
    """[(branch, (xi, eta) array (n+1, 2) closed)] with xi unwrapped around the loop."""
    from ssm_lib.io.dataset import dataset_to_ostium_loops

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
def fig_ostium_loops(
    meshes_ds: xr.Dataset,
    samples: Sequence[str] | None = None,
    max_samples: int = 4,
    size=(1600, 600),
) -> FigureOutput:
    """Fig. 3.9: the ostium loops on the parent of up to ``max_samples`` samples, one camera.

    Needs a ragged mesh dataset with ostium loops (stage 03 ``branches`` or later).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    chosen = list(samples) if samples is not None else ids[:max_samples]
    meshes = _meshes(meshes_ds, chosen)
    # Each sample centred on itself (real meshes come in their scanner frames, far apart); the
    # camera's direction and scale stay the same for all.
    shift = {sid: np.asarray(m.center, float) for sid, m in meshes.items()}
    loops_of = {
        sid: [(b, p - shift[sid]) for b, p in _loops_of(meshes_ds, sid, meshes[sid])]
        for sid in chosen
    }
    meshes = {sid: m.translate(-shift[sid], inplace=False) for sid, m in meshes.items()}
    pts = [m.points for m in meshes.values()]
    cam = cohort_camera(pts, arch_view(np.concatenate(pts)))
    panels, html = [], None
    for sid in chosen:
        loops = loops_of[sid]
        items = [(meshes[sid], {"color": "lightgray", "smooth_shading": True})]
        for k, (_, pts) in enumerate(loops):
            items.append(
                (_polyline(pts, radius=0.004 * meshes[sid].length), {"color": BRANCH_COLORS[k % 5]})
            )
        names = ", ".join(b for b, _ in loops)
        panels.append({"items": items, "title": f"{sid}\n{names}"})
        if html is None:
            mesh = meshes[sid].copy()
            mesh.point_data["z"] = mesh.points[:, 2]
            html = _plotly_surface(
                mesh,
                "z",
                f"{sid}: ostium loops on the parent",
                colorscale="Greys",
                lines=[(p, b) for b, p in loops],
            )
    img = render_panels(panels, (size[0] // len(panels), size[1]), camera=cam)
    return FigureOutput(img, html)


def _lengths(ds: xr.Dataset) -> tuple[list[str], np.ndarray, list[np.ndarray]]:
    ids = [str(s) for s in ds["sample"].values]
    meshes = _meshes(ds)
    est = [mesh_centerline_length(meshes[s]) for s in ids]
    if "centerline_length" in ds and ds["centerline_length"].dims == ("sample",):
        lengths = np.asarray(ds["centerline_length"].values, float)
    else:
        lengths = np.array([e[0] for e in est])
    return ids, lengths, [e[1] for e in est]


def fig_scaling(before_ds: xr.Dataset, after_ds: xr.Dataset, size=(1500, 600)) -> FigureOutput:
    """Fig. 3.10: centerline lengths before and after scaling, and the centerlines overlaid
    (projected on the x-z plane) before and after.

    Needs two ragged mesh datasets with ``eta`` (before: stage 02/03; after: stage 04). The length
    is the dataset's ``centerline_length(sample)`` if present, else :func:`mesh_centerline_length`.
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


def fig_field_surface(
    meshes_ds: xr.Dataset, field_name: str, sample: str | None = None, size=(1200, 600)
) -> FigureOutput:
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
    front = arch_view(mesh.points)
    for view, name in ((front, "front"), (opposite(front), "back")):
        items = [
            (
                mesh,
                dict(
                    kw,
                    show_scalar_bar=name == "back",
                    smooth_shading=True,
                    scalar_bar_args=_bar(_FIELD_STYLE[field_name]["label"]),
                ),
            )
        ]
        items.append((zero, {"color": "black"}))
        panels.append(
            {
                "items": items,
                "title": f"{sid}: {field_name} ({name})",
                "camera": cohort_camera([mesh.points], view),
            }
        )
    img = render_panels(panels, (size[0] // 2, size[1]))
    scale = (
        "RdBu"
        if field_name == "gsdf"
        else (
            "Magma_r"
            if field_name == "gdf"
            else [[0, MEMBERSHIP_COLORS[0]], [0.5, MEMBERSHIP_COLORS[1]], [1, MEMBERSHIP_COLORS[2]]]
        )
    )
    clim = kw.get("clim", (None, None)) if field_name == "gsdf" else (None, None)
    html = _plotly_surface(
        mesh,
        field_name,
        f"{sid}: {field_name} on the surface",
        colorscale=scale,
        cmin=clim[0],
        cmax=clim[1],
    )
    return FigureOutput(img, html)


def fig_field_plane(
    meshes_ds: xr.Dataset, field_name: str, sample: str | None = None, size=(1400, 700)
) -> FigureOutput:
    """Figs. 3.15 / 3.18 / 3.20: the same field in the (xi, eta) plane, with the GSDF zero level
    set (and the ostium loops, dashed, when the dataset has them).

    Needs the stage-05 ragged mesh dataset (``xi``, ``eta``, ``field_name``).
    """
    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    tri, src = _plane_triangles(xi, eta, faces_array(mesh))
    vals = np.asarray(mesh.point_data[field_name], float)[src]
    kw = _field_kwargs(field_name, vals)
    fig = _mpl_figure(size)
    ax = fig.add_subplot(1, 1, 1)
    if field_name == "membership":
        from matplotlib.colors import ListedColormap

        fc = np.median(vals[tri.triangles], axis=1)  # the majority of the three labels
        pc = ax.tripcolor(
            tri, facecolors=fc, cmap=ListedColormap(MEMBERSHIP_COLORS), vmin=-1.5, vmax=1.5
        )
        cb = fig.colorbar(pc, ax=ax, ticks=[-1, 0, 1])
    else:
        pc = ax.tripcolor(
            tri, vals, shading="gouraud", cmap=kw["cmap"], vmin=kw["clim"][0], vmax=kw["clim"][1]
        )
        cb = fig.colorbar(pc, ax=ax)
    cb.set_label(_FIELD_STYLE[field_name]["label"])
    if "gsdf" in mesh.point_data:
        ax.tricontour(
            tri,
            np.asarray(mesh.point_data["gsdf"], float)[src],
            levels=[0.0],
            colors="black",
            linewidths=1.5,
        )
    for branch, uv in _loop_params(meshes_ds, sid, mesh):
        ax.plot(*uv.T, "--", color="white", lw=1)
        ax.text(uv[:, 0].mean(), uv[:, 1].max() + 0.01, branch, ha="center", fontsize=8)
    _plane_axes(ax, f"{sid}: {field_name} in the (xi, eta) plane (black: GSDF = 0)")
    return FigureOutput(fig)


# --------------------------------------------------------------------------- 3.16
def fig_gdf_shifted_plane(
    meshes_ds: xr.Dataset, sample: str | None = None, size=(1500, 500), max_loops: int = 3
) -> FigureOutput:
    """Fig. 3.16: the GDF in the (xi, eta) plane, shifted in xi for each ostium so that its loop
    lies in the middle, away from the xi = +-pi seam (the shift under which the membership is
    decided, :mod:`ssm_lib.geometry.gsdf`), with that loop's polygon (white).

    Needs the stage-05 ragged mesh dataset with ``gdf`` and the ostium loops.
    """
    from ssm_lib.io.dataset import dataset_to_ostium_loops

    ids = [str(s) for s in meshes_ds["sample"].values]
    sid = _pick(ids, sample)
    mesh = _meshes(meshes_ds, [sid])[sid]
    xi, eta = np.asarray(mesh.point_data["xi"]), np.asarray(mesh.point_data["eta"])
    gdf = np.asarray(mesh.point_data["gdf"], float)
    loops = [lp for lp in dataset_to_ostium_loops(meshes_ds) if lp.sample == sid][:max_loops]
    kw = _field_kwargs("gdf", gdf)
    fig = _mpl_figure(size)
    for k, lp in enumerate(loops):
        u = np.unwrap(xi[lp.vertices])
        shift = 0.5 * (u.min() + u.max())
        xs = (xi - shift + np.pi) % (2 * np.pi) - np.pi
        tri, src = _plane_triangles(xs, eta, faces_array(mesh))
        ax = fig.add_subplot(1, max(1, len(loops)), k + 1)
        pc = ax.tripcolor(
            tri,
            gdf[src],
            shading="gouraud",
            cmap=kw["cmap"],
            vmin=kw["clim"][0],
            vmax=kw["clim"][1],
        )
        ax.plot(
            np.r_[u, u[:1]] - shift, np.r_[eta[lp.vertices], eta[lp.vertices][:1]], "w-", lw=1.5
        )
        _plane_axes(ax, f"{lp.branch}: xi shifted by {shift:+.2f} rad")
    if loops:
        fig.colorbar(pc, ax=fig.axes, label=_FIELD_STYLE["gdf"]["label"], shrink=0.8)
    fig.suptitle(f"{sid}: the GDF with each ostium moved off the seam")
    return FigureOutput(fig)
