"""The thesis's figures of the first stages (3.1 to 3.3, 3.6 to 3.8): the input meshes, the parents
over them, the parent centerlines with their landmarks, and the parents with holes. Each sample
is drawn in its own panel, seen along the normal of its arch's plane
(:func:`ssm_lib.viz.render.arch_view`): real meshes come in their scanners' frames."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.viz.render import (
    BRANCH_COLORS,
    FigureOutput,
    _loops_of,
    _meshes,
    _polyline,
    arch_view,
    cohort_camera,
    render_panels,
)

GREY = {"color": "lightgray", "smooth_shading": True}


def _chosen(ds: xr.Dataset, samples, max_samples: int) -> list[str]:
    ids = [str(s) for s in ds["sample"].values]
    return [s for s in samples if s in ids] if samples is not None else ids[:max_samples]


def _panels(panels: list[dict], focus: list[np.ndarray], size, cols: int = 4, views=None):
    """Render panels, each with the camera that frames its ``focus`` points in the arch view
    of its ``views`` points (default the same)."""
    for p, pts, v in zip(panels, focus, views or focus, strict=True):
        p["camera"] = cohort_camera([pts], arch_view(v))
    cols = max(1, min(cols, len(panels)))
    rows = (len(panels) + cols - 1) // cols
    return render_panels(panels, (size[0] // cols, size[1] // rows), cols=cols)


def fig_inputs(
    cohort_ds: xr.Dataset, samples: Sequence[str] | None = None, max_samples=8, size=(1600, 900)
) -> FigureOutput:
    """Fig. 3.1: the input meshes as the cohort stage opened them."""
    chosen = _chosen(cohort_ds, samples, max_samples)
    meshes = _meshes(cohort_ds, chosen)
    panels = [{"items": [(meshes[s], GREY)], "title": s} for s in chosen]
    return FigureOutput(_panels(panels, [meshes[s].points for s in chosen], size), None)


def fig_parents_over_inputs(
    cohort_ds, parent_ds, samples=None, max_samples=8, size=(1600, 900)
) -> FigureOutput:
    """Fig. 3.2: each parent (gold) inside its input mesh (grey, see-through)."""
    chosen = [s for s in _chosen(parent_ds, samples, max_samples) if s in cohort_ds["sample"]]
    inputs, parents = _meshes(cohort_ds, chosen), _meshes(parent_ds, chosen)
    panels = [
        {
            "items": [
                (inputs[s], {"color": "lightgray", "opacity": 0.35}),
                (parents[s], {"color": "gold", "smooth_shading": True}),
            ],
            "title": s,
        }
        for s in chosen
    ]
    # seen as its parent is (an input's root may hang lower than its descending aorta)
    focus = [inputs[s].points for s in chosen]
    return FigureOutput(
        _panels(panels, focus, size, views=[parents[s].points for s in chosen]), None
    )


def fig_parent_centerlines(
    parent_ds, centerlines_ds, samples=None, max_samples=8, size=(1600, 900)
) -> FigureOutput:
    """Fig. 3.3: each parent centerline (red) in its parent (see-through), with the landmarks
    of the anatomical cuts: the first and last ostia (black), the cuts (blue)."""
    from ssm_lib.io.dataset import dataset_to_centerlines

    chosen = _chosen(parent_ds, samples, max_samples)
    parents = _meshes(parent_ds, chosen)
    cls = dataset_to_centerlines(centerlines_ds)
    ids = [str(s) for s in centerlines_ds["sample"].values]
    panels = []
    for s in chosen:
        r = 0.006 * parents[s].length
        items = [
            (parents[s], {"color": "lightgray", "opacity": 0.35}),
            (_polyline(cls[s].points, closed=False, radius=r), {"color": "crimson"}),
        ]
        if "landmark_point" in centerlines_ds:
            import pyvista as pv

            marks = centerlines_ds["landmark_point"].values[ids.index(s)]
            for k, p in enumerate(marks):
                if np.isfinite(p).all():
                    colour = "royalblue" if k in (0, len(marks) - 1) else "black"
                    items.append((pv.Sphere(radius=3 * r, center=p), {"color": colour}))
        length = float(cls[s].abscissa[-1])
        panels.append({"items": items, "title": f"{s}: {length:.0f} mm"})
    return FigureOutput(_panels(panels, [parents[s].points for s in chosen], size), None)


def fig_parent_holes(holes_ds, samples=None, max_samples=8, size=(1600, 900)) -> FigureOutput:
    """Figs. 3.6 and 3.7: each parent with holes, the holes' boundaries (the ostium loops)
    highlighted, one colour per branch."""
    chosen = _chosen(holes_ds, samples, max_samples)
    meshes = _meshes(holes_ds, chosen)
    panels = []
    for s in chosen:
        loops = _loops_of(holes_ds, s, meshes[s])
        items = [(meshes[s], GREY)]
        for k, (_, pts) in enumerate(loops):
            items.append(
                (_polyline(pts, radius=0.005 * meshes[s].length), {"color": BRANCH_COLORS[k % 5]})
            )
        panels.append({"items": items, "title": f"{s}: {', '.join(b for b, _ in loops)}"})
    return FigureOutput(_panels(panels, [meshes[s].points for s in chosen], size), None)


def fig_holes_and_filled(holes_ds, parent_ds, samples=None, max_samples=8, size=(1600, 900)):
    """Fig. 3.8: each parent with holes (grey) against its filled parent: the patches gold."""
    chosen = [s for s in _chosen(holes_ds, samples, max_samples) if s in parent_ds["sample"]]
    holes, filled = _meshes(holes_ds, chosen), _meshes(parent_ds, chosen)
    panels = []
    for s in chosen:
        items = [(holes[s], GREY)]
        f = filled[s]
        if "patch" in f.point_data and (np.asarray(f["patch"]) > 0).any():
            patch = f.extract_points(np.asarray(f["patch"]) > 0, adjacent_cells=True)
            items.append((patch, {"color": "gold", "smooth_shading": True}))
        panels.append({"items": items, "title": s})
    return FigureOutput(_panels(panels, [holes[s].points for s in chosen], size), None)
