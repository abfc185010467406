"""Clinical measurements of one thoracic aorta from its parent centerline and ostium loops (mm).

Segments, along the parent centerline from its proximal end: the **ascending** aorta up to the
first ostium (the brachiocephalic), the **arch** from the first ostium to the last (the left
subclavian), the **descending** aorta beyond it (Ishimaru's zones 0-2 are the arch here). The
ostia sit on the centerline where their loop's centroid projects.

Definitions (and where they come from):

- ``*_max_diameter_mm`` and ``*_max_at_mm``: twice the largest inscribed radius in each segment
  and its abscissa (the maximal inscribed sphere, a lower bound of the caliper diameter on an
  oval section).
- ``arch_width_mm``, ``arch_height_mm``, ``arch_height_width``: Ou et al. 2004 (J Thorac
  Cardiovasc Surg 127:69): the width W is the horizontal distance between the ascending and the
  descending centerline at one level, the height H the largest height of the arch's centerline
  above that level. Ou took the level of the right pulmonary artery; the surface has none, so
  the level here is the height of the centerline's proximal end (the same anatomy in every
  sample after the parent stage's cuts). H/W is Ou's "gothic" index.
- ``arch_type`` (1, 2, 3) and ``arch_type_lcca``: the vertical distance from the origin of the
  brachiocephalic (its ostium loop's centroid) to the top of the arch's outer curvature, in
  diameters of the left common carotid: type I below 1, II 1 to 2, III above 2 (the rule of
  the endovascular literature, e.g. Madhwal et al. 2008, J Endovasc Ther 15:231). NaN without
  an LCCA diameter (no LCCA vessel in the model's cohort).
- ``*_tortuosity``: centerline length over chord of each segment (the distance metric of
  Bullitt et al. 2003); the descending one from where the centerline comes back down to the
  level of its proximal end (below the arch: the distal arch's bend is not counted) to its
  distal end; descending thoracic values of about 1.05 to 1.15 are usual.
- ``mean_curvature_per_mm`` and ``mean_torsion_per_mm``: of the centerline smoothed over 5 mm,
  |r' x r''| / |r'|^3 and |(r' x r'') . r'''| / |r' x r''|^2, averaged over its length.
- ``bca_lcca_spacing_mm``, ``lcca_lsa_spacing_mm``: the abscissa between consecutive ostia
  along the centerline (NaN when two share an ostium); ``*_distance_mm``: the straight
  distance between the ostium loops' centroids, which lie on the outer wall, where the
  spacing is longer than on the centerline (by about (R + r) / R on an arch of radius R); ``*_ostium_area_mm2``: the area of each ostium loop projected
  on its best-fit plane; ``bovine``: 1 when the BCA and LCCA share one ostium.
- ``*_takeoff_deg``: each head vessel's takeoff angle (stage 05's), the angle between the
  vessel's first direction and the parent's tangent at its ostium.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

#: each metric's unit, in the order the metrics stage writes them
UNITS = {
    "ascending_max_diameter_mm": "mm",
    "ascending_max_at_mm": "mm",
    "arch_max_diameter_mm": "mm",
    "arch_max_at_mm": "mm",
    "descending_max_diameter_mm": "mm",
    "descending_max_at_mm": "mm",
    "arch_width_mm": "mm",
    "arch_height_mm": "mm",
    "arch_height_width": "1",
    "arch_type": "1",
    "arch_type_lcca": "LCCA diameters",
    "ascending_tortuosity": "1",
    "arch_tortuosity": "1",
    "descending_tortuosity": "1",
    "mean_curvature_per_mm": "1/mm",
    "mean_torsion_per_mm": "1/mm",
    "bca_lcca_spacing_mm": "mm",
    "lcca_lsa_spacing_mm": "mm",
    "bca_lcca_distance_mm": "mm",
    "lcca_lsa_distance_mm": "mm",
    "bca_ostium_area_mm2": "mm2",
    "lcca_ostium_area_mm2": "mm2",
    "lsa_ostium_area_mm2": "mm2",
    "bovine": "1",
    "bca_takeoff_deg": "deg",
    "lcca_takeoff_deg": "deg",
    "lsa_takeoff_deg": "deg",
}
METRICS = tuple(UNITS)


def loop_area(points: np.ndarray) -> float:
    """Area (mm2) of a closed loop projected on its best-fit plane (the shoelace formula)."""
    p = np.asarray(points, float)
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    u, v = c @ vt[0], c @ vt[1]
    return float(0.5 * abs(np.dot(u, np.roll(v, -1)) - np.dot(v, np.roll(u, -1))))


def curvature_torsion(points: np.ndarray, smooth_mm: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Curvature and |torsion| (1/mm) along a polyline resampled every 1 mm and smoothed with a
    Gaussian of ``smooth_mm`` (the derivatives of a raw centerline are noise)."""
    from ssm_lib.geometry.centerline import resample

    r = gaussian_filter1d(
        resample(np.asarray(points, float), 1.0), smooth_mm, axis=0, mode="nearest"
    )
    d1, d2 = np.gradient(r, axis=0), None
    d2 = np.gradient(d1, axis=0)
    d3 = np.gradient(d2, axis=0)
    cross = np.cross(d1, d2)
    nc = np.linalg.norm(cross, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = nc / np.linalg.norm(d1, axis=1) ** 3
        tau = np.abs(np.einsum("ij,ij->i", cross, d3)) / nc**2
    k = max(1, int(2 * smooth_mm))  # the smoothed ends are not the vessel's
    return kappa[k:-k], np.nan_to_num(tau[k:-k], nan=0.0, posinf=0.0)


def _segment_max(radius, s, lo, hi):
    inside = (s >= lo) & (s <= hi)
    if not inside.any():
        return np.nan, np.nan
    i = np.flatnonzero(inside)[np.argmax(radius[inside])]
    return float(2.0 * radius[i]), float(s[i])


def _tortuosity(points, s, lo, hi):
    inside = (s >= lo) & (s <= hi)
    if inside.sum() < 3:
        return np.nan
    p = points[inside]
    chord = np.linalg.norm(p[-1] - p[0])
    return float((s[inside][-1] - s[inside][0]) / chord) if chord > 0 else np.nan


def morphometrics(
    centerline,
    loops: list[tuple[str, np.ndarray]],
    superior: np.ndarray,
    wall: np.ndarray | None = None,
    lcca_diameter: float = np.nan,
    takeoff: dict | None = None,
) -> dict[str, float]:
    """The metrics of :data:`METRICS` for one aorta.

    ``centerline``: its parent :class:`ssm_lib.geometry.centerline.Centerline` (root to
    outlet, mm); ``loops``: (branch name, loop points) of its ostia in order along the arch
    ("BCA+LCCA" for a shared ostium); ``superior``: the patient's superior direction;
    ``wall``: the parent wall's points (for the top of the arch's outer curvature; default the
    centerline's top plus its radius); ``lcca_diameter`` (mm) for the arch type; ``takeoff``:
    {branch: takeoff angle, degrees}.
    """
    from scipy.spatial import cKDTree

    p, r, s = (
        np.asarray(a, float) for a in (centerline.points, centerline.radius, centerline.abscissa)
    )
    up = np.asarray(superior, float) / np.linalg.norm(superior)
    tree = cKDTree(p)
    at = {name: float(s[tree.query(np.asarray(pts).mean(axis=0))[1]]) for name, pts in loops}
    first, last = min(at.values()), max(at.values())
    out = dict.fromkeys(METRICS, np.nan)
    for seg, lo, hi in (
        ("ascending", 0.0, first),
        ("arch", first, last),
        ("descending", last, s[-1]),
    ):
        out[f"{seg}_max_diameter_mm"], out[f"{seg}_max_at_mm"] = _segment_max(r, s, lo, hi)
        out[f"{seg}_tortuosity"] = _tortuosity(p, s, lo, hi)
    # Ou et al.: width and height at the level of the proximal end
    h = p @ up
    level = h[0]
    apex = int(np.argmax(h))
    down = np.flatnonzero((np.arange(len(h)) > apex) & (h <= level))
    # the descending thoracic aorta proper starts below the arch, at that level (the distal
    # arch's own bend is not its tortuosity)
    start = s[down[0]] if len(down) else last
    out["descending_tortuosity"] = _tortuosity(p, s, max(start, last), s[-1])
    if len(down):
        j = down[0]
        horizontal = (p[j] - p[0]) - ((p[j] - p[0]) @ up) * up
        out["arch_width_mm"] = float(np.linalg.norm(horizontal))
        out["arch_height_mm"] = float(h[apex] - level)
        out["arch_height_width"] = out["arch_height_mm"] / out["arch_width_mm"]
    kappa, tau = curvature_torsion(p)
    out["mean_curvature_per_mm"] = float(np.mean(kappa))
    out["mean_torsion_per_mm"] = float(np.mean(tau))
    names = [n for n, _ in loops]
    out["bovine"] = float(any("+" in n for n in names))
    centre = {name: np.asarray(pts).mean(axis=0) for name, pts in loops}
    for a, b in (("BCA", "LCCA"), ("LCCA", "LSA")):
        if a in at and b in at:
            out[f"{a.lower()}_{b.lower()}_spacing_mm"] = abs(at[b] - at[a])
            out[f"{a.lower()}_{b.lower()}_distance_mm"] = float(
                np.linalg.norm(centre[b] - centre[a])
            )
    for name, pts in loops:
        for part in name.split("+")[:1]:  # a shared ostium's area is the first branch's
            if part in ("BCA", "LCCA", "LSA"):
                out[f"{part.lower()}_ostium_area_mm2"] = loop_area(pts)
    bca = next((np.asarray(pts) for n, pts in loops if n.split("+")[0] == "BCA"), None)
    if bca is not None and np.isfinite(lcca_diameter) and lcca_diameter > 0:
        top = float((wall @ up).max()) if wall is not None else float(h[apex] + r[apex])
        out["arch_type_lcca"] = (top - float(bca.mean(axis=0) @ up)) / lcca_diameter
        out["arch_type"] = float(1 + (out["arch_type_lcca"] >= 1.0) + (out["arch_type_lcca"] > 2.0))
    for b, angle in (takeoff or {}).items():
        key = f"{b.lower()}_takeoff_deg"
        if key in out:
            out[key] = float(angle)
    return out
