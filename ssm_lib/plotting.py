"""Off-screen 3-D pictures for the notebooks and reports (pyvista; the same camera per sample)."""

from __future__ import annotations

from pathlib import Path

ROLE_COLORS = {"inlet": "royalblue", "outlet": "seagreen", "branch": "crimson",
               "other": "orange"}


def render_cohort(results: dict, path, *, max_samples: int = 12, cols: int = 6,
                  panel=(300, 420)) -> Path:
    """A contact sheet of ingested samples ({sample: IngestedSample}): each surface seen from the
    front (looking along +y) with its ends as spheres coloured by role and labelled by name."""
    import pyvista as pv

    names = list(results)[:max_samples]
    cols = max(1, min(cols, len(names)))
    rows = max(1, (len(names) + cols - 1) // cols)
    pl = pv.Plotter(off_screen=True, shape=(rows, cols), border=False,
                    window_size=(panel[0] * cols, panel[1] * rows))
    for k, sid in enumerate(names):
        res = results[sid]
        pl.subplot(k // cols, k % cols)
        pl.add_mesh(res.mesh, color="lightgray", smooth_shading=True)
        for e in res.aorta.ends:
            pl.add_mesh(pv.Sphere(radius=max(2.5, 0.5 * e.radius), center=e.center),
                        color=ROLE_COLORS.get(e.role, "black"))
        pl.add_point_labels([e.center for e in res.aorta.ends],
                            [e.name for e in res.aorta.ends], font_size=10,
                            shape_opacity=0.4, always_visible=True, show_points=False)
        pl.add_text(sid, font_size=8)
        pl.view_xz()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(path))
    pl.close()
    return path
