"""The morphometrics of a model shape (a point of the model on its (xi, eta) grid), so a mode can
be read in clinical terms: "PC 1 +2 sd: ascending diameter +6 mm, arch height +9 mm".

On the grid each eta row is a ring around the vessel: its centroid is a centerline point and
its mean distance to the centroid the radius there (the ring's, not a maximal inscribed
sphere's as on a sample's own parent). The ostia are the GSDF zero contours. The definitions
are those of :mod:`ssm_lib.geometry.morphometrics`, in the model's frame and mm (the samples
were scaled to one centerline length and aligned).
"""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.ends import arch_branch_names
from ssm_lib.geometry.morphometrics import morphometrics

#: the metrics a model shape shows beside the explorers' sliders (short names, units)
SHOWN = (
    ("ascending_max_diameter_mm", "ascending diameter", "mm"),
    ("arch_height_mm", "arch height", "mm"),
    ("arch_width_mm", "arch width", "mm"),
    ("arch_height_width", "H/W", ""),
    ("descending_tortuosity", "descending tortuosity", ""),
    ("lcca_lsa_spacing_mm", "LCCA-LSA", "mm"),
)


def shape_metrics(values: np.ndarray, xi: np.ndarray, eta: np.ndarray, faces) -> dict:
    """The metrics of one model shape: ``values`` (n_vertex, 4) of x, y, z, gsdf on the grid
    (the parent's rows), ``xi``/``eta`` per vertex, ``faces`` the grid's triangles. Superior
    is +z (the aligned frame is the GPA reference's patient frame). Ostium areas are not
    measured here (NaN)."""
    from ssm_lib.shape.generate import contour_loops, shape_mesh, zero_level_set

    v = np.asarray(values, float)
    order = np.lexsort((xi, eta))
    n_eta = len(np.unique(np.round(eta, 9)))
    rings = v[order, :3].reshape(n_eta, -1, 3)
    centre = rings.mean(axis=1)
    radius = np.linalg.norm(rings - centre[:, None], axis=2).mean(axis=1)
    cl = Centerline(centre, radius, arc_length(centre))
    pieces = contour_loops(zero_level_set(shape_mesh(v, np.asarray(faces))), step=0.5)
    if not pieces:
        return morphometrics(cl, [("BCA", centre[len(centre) // 2][None])], np.array([0, 0, 1.0]))
    _, at = _nearest(cl.points, np.array([p.mean(axis=0) for p in pieces]))
    pieces = [pieces[i] for i in np.argsort(cl.abscissa[at], kind="stable")]
    loops = list(zip(arch_branch_names(len(pieces)), pieces, strict=True))
    out = morphometrics(cl, loops, np.array([0.0, 0.0, 1.0]))
    for k in out:
        if k.endswith("_ostium_area_mm2"):
            out[k] = np.nan  # the contour pieces are points, not ordered loops
    return out


def _nearest(points, queries):
    from scipy.spatial import cKDTree

    return cKDTree(points).query(queries)


def metrics_text(shape: dict, mean: dict) -> str:
    """The shown metrics of a shape against the mean's: "ascending diameter 35.1 mm (+2.0)"."""
    parts = []
    for key, name, unit in SHOWN:
        a, b = shape.get(key, np.nan), mean.get(key, np.nan)
        if np.isfinite(a):
            d = f" ({a - b:+.{2 if not unit else 1}f})" if np.isfinite(b) else ""
            parts.append(f"{name} {a:.{2 if not unit else 1}f}{(' ' + unit) if unit else ''}{d}")
    return ", ".join(parts)
