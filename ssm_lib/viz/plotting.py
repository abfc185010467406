"""Off-screen 3-D pictures for the notebooks and reports (pyvista; the same camera per sample)."""

from __future__ import annotations

from pathlib import Path

ROLE_COLORS = {"inlet": "royalblue", "outlet": "seagreen", "branch": "crimson", "other": "orange"}


def render_cohort(results: dict, path, **kw) -> Path:
    """A contact sheet of ingested samples ({sample: IngestedSample}): each surface seen along
    the normal of its arch's plane with its ends as spheres coloured by role and labelled by name."""
    import pyvista as pv

    def draw(pl, sid, res):
        pl.add_mesh(res.mesh, color="lightgray", smooth_shading=True)
        for e in res.aorta.ends:
            pl.add_mesh(
                pv.Sphere(radius=max(2.5, 0.5 * e.radius), center=e.center),
                color=ROLE_COLORS.get(e.role, "black"),
            )
        pl.add_point_labels(
            [e.center for e in res.aorta.ends],
            [e.name for e in res.aorta.ends],
            font_size=10,
            shape_opacity=0.4,
            always_visible=True,
            show_points=False,
        )

    return _sheet(results, path, draw, **kw)


def _points_of(item):
    """The points of what a sheet panel draws: a mesh, a parent (its ``filled`` mesh) or an
    ingested sample (its ``mesh``)."""
    for name in ("filled", "mesh"):
        if hasattr(item, name):
            return getattr(item, name).points
    return item.points


def _sheet(meshes: dict, path, draw, *, max_samples=12, cols=6, panel=(300, 420)) -> Path:
    """A contact sheet: ``draw(plotter, sample, mesh)`` in one panel per sample, each seen
    along the normal of its arch's plane (:func:`ssm_lib.viz.render.arch_view`)."""
    import numpy as np
    import pyvista as pv

    from ssm_lib.viz.render import arch_view, cohort_camera

    names = list(meshes)[:max_samples]
    cols = max(1, min(cols, len(names)))
    rows = max(1, (len(names) + cols - 1) // cols)
    pl = pv.Plotter(
        off_screen=True,
        shape=(rows, cols),
        border=False,
        window_size=(panel[0] * cols, panel[1] * rows),
    )
    for k, sid in enumerate(names):
        pl.subplot(k // cols, k % cols)
        draw(pl, sid, meshes[sid])
        pl.add_text(sid, font_size=8)
        pts = np.asarray(_points_of(meshes[sid]))
        pl.camera_position = cohort_camera([pts], arch_view(pts))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(path))
    pl.close()
    return path


def render_parents(parents: dict, path, **kw) -> Path:
    """Each parent with holes (grey), its filled patches (gold), its ostium loops (red,
    labelled) and its landmarks on the centerline (the first and last ostia black, the
    anatomical cuts blue), ``parents`` being ``{sample: ssm_lib.geometry.parent.Parent}``: the
    thesis's Figure 3.9."""
    import numpy as np
    import pyvista as pv

    from ssm_lib.geometry.parent import patch_field

    def draw(pl, sid, par):
        marks = getattr(par, "landmarks", None)
        # see-through where there are landmarks: they lie on the centerline, inside
        opacity = 1.0 if marks is None else 0.55
        pl.add_mesh(par.with_holes, color="lightgray", smooth_shading=True, opacity=opacity)
        patch = patch_field(par) > 0
        if patch.any():
            pl.add_mesh(
                par.filled.extract_points(patch, adjacent_cells=True),
                color="gold",
                smooth_shading=True,
            )
        pts = np.asarray(par.with_holes.points)
        for lp in par.loops:
            ring = pts[lp.vertices]
            pl.add_mesh(
                pv.lines_from_points(np.vstack([ring, ring[:1]])), color="crimson", line_width=4
            )
        if par.loops:
            pl.add_point_labels(
                [pts[lp.vertices].mean(axis=0) for lp in par.loops],
                [lp.branch for lp in par.loops],
                font_size=9,
                shape_opacity=0.3,
                always_visible=True,
                show_points=False,
            )
        if marks is not None:  # the first and last ostia (black), the anatomical cuts (blue)
            pl.add_mesh(pv.lines_from_points(par.centerline.points), color="dimgray", line_width=2)
            scale = 0.02 * par.filled.length
            for k, (point, at) in enumerate(zip(marks.points, marks.abscissa, strict=True)):
                if np.isfinite(at):
                    colour = "royalblue" if k in (0, 3) else "black"
                    pl.add_mesh(pv.Sphere(radius=scale, center=point), color=colour)

    return _sheet(parents, path, draw, **kw)


def render_field(meshes: dict, field: str, path, *, cmap="twilight", clim=None, **kw) -> Path:
    """Each surface coloured by a point field (the same colour range for all)."""

    def draw(pl, sid, mesh):
        pl.add_mesh(
            mesh, scalars=field, cmap=cmap, clim=clim, smooth_shading=True, show_scalar_bar=False
        )

    return _sheet(meshes, path, draw, **kw)


def plot_parameter_plane(meshes: dict, loops: dict, path, *, max_samples=6) -> Path:
    """The (xi, eta) plane of each sample: its triangles (edges), with the ostium loops -
    the thesis's Figure 3.5 (a folded map would show overlapping triangles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.collections import LineCollection

    from ssm_lib.geometry.mesh import faces_array

    names = list(meshes)[:max_samples]
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 4.2), squeeze=False)
    for ax, sid in zip(axes[0], names):
        m = meshes[sid]
        xi, eta = np.asarray(m["xi"]), np.asarray(m["eta"])
        f = faces_array(m)
        e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = e[np.abs(xi[e[:, 0]] - xi[e[:, 1]]) < np.pi]  # seam edges would span the plane
        segs = np.stack([np.column_stack([xi[e[:, k]], eta[e[:, k]]]) for k in (0, 1)], axis=1)
        ax.add_collection(LineCollection(segs, linewidths=0.1, colors="0.55"))
        for branch, (lx, le) in loops.get(sid, []):
            ax.fill(lx, le, color="crimson", alpha=0.5)
            ax.text(np.mean(lx), np.mean(le), branch, fontsize=7, ha="center")
        ax.set(xlim=(-np.pi, np.pi), ylim=(0, 1), xlabel="xi (rad)", title=sid)
        ax.title.set_fontsize(8)
    axes[0][0].set_ylabel("eta")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_vessels(parents: dict, vessels: dict, path, **kw) -> Path:
    """Each scaled parent (grey, translucent) with its head vessels as tubes along their
    centerlines with their radii (one colour per slot) and a dot at each ostium centroid;
    ``vessels`` is ``{sample: {branch: ssm_lib.geometry.vessels.Vessel}}``."""
    import pyvista as pv

    colours = {"BCA": "tab:red", "LCCA": "tab:green", "LSA": "tab:blue"}

    def draw(pl, sid, mesh):
        pl.add_mesh(mesh, color="lightgray", opacity=0.35, smooth_shading=True)
        for b, v in vessels.get(sid, {}).items():
            line = pv.lines_from_points(v.points)
            line["radius"] = v.radius
            tube = line.tube(scalars="radius", absolute=True, n_sides=16)
            pl.add_mesh(tube, color=colours.get(b, "tab:orange"), smooth_shading=True)
            pl.add_mesh(pv.PolyData(v.ostium_center[None]), color="black", point_size=8)

    return _sheet({s: parents[s] for s in vessels if s in parents}, path, draw, **kw)
