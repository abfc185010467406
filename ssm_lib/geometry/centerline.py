"""Centerlines refined on the surface: a voxel medial path made smooth and centred, with radii.

The interior skeleton (:mod:`ssm_lib.geometry.skeleton`) gives a path through the vessel on a 1 mm grid;
in a wide vessel it wanders (the medial penalty is weak there). Here the path is resampled and
moved, a few times, to the centroid of the surface's cross-section perpendicular to it, except
where the section is not the vessel's own (at an ostium it merges with a branch, at an open end it
is cut): there the smoothed path is kept. Near an open end the centerline follows the end's axis
(the loop's centre and normal). Radii are the distance to the nearest surface point (the maximal
inscribed sphere).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d


@dataclass
class Centerline:
    """A centerline (mm): ``points`` (n, 3) every ~``step`` mm, ``radius`` (n,) of the maximal
    inscribed sphere, ``abscissa`` (n,) arc length from the first point."""

    points: np.ndarray
    radius: np.ndarray
    abscissa: np.ndarray


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (mm) along a polyline of shape (n, 3), starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def resample(points: np.ndarray, step: float) -> np.ndarray:
    """A polyline resampled at equal arc-length steps (the last point kept)."""
    s = arc_length(points)
    q = np.append(np.arange(0.0, s[-1], step), s[-1])
    return np.column_stack([np.interp(q, s, points[:, k]) for k in range(3)])


def inscribed_radius(mesh, points: np.ndarray) -> np.ndarray:
    """Distance (mm) from each point to the nearest point of the surface."""
    _, closest = mesh.find_closest_cell(points, return_closest_point=True)
    return np.linalg.norm(np.asarray(closest) - points, axis=1)


def refine_centerline(
    mesh,
    path: np.ndarray,
    *,
    start=None,
    end=None,
    step: float = 1.0,
    iterations: int = 3,
    cutter=None,
) -> Centerline:
    """Refine a medial path through ``mesh`` into a smooth, centred centerline.

    ``path`` (n, 3) runs from ``start`` to ``end``; each of these, when the vessel is open there,
    is ``(center, outward normal, radius)`` of the end's loop, and anchors the centerline on the
    end's axis. Sections are taken every 2 mm; the result is resampled every ``step`` mm.
    ``cutter`` is a :class:`ssm_lib.geometry.ends.SectionCutter` of ``mesh`` to reuse (built if None).
    """
    from ssm_lib.geometry.sections import Section, SectionCutter

    cross_section = cutter if cutter is not None else SectionCutter(mesh)
    pts = resample(np.asarray(path, float), 2.0)
    # At an open end: drop what lies behind the end's plane, and put the stretch within half a
    # radius of it on the end's axis (a section there would cross the open boundary; over half a
    # radius a bent vessel leaves its end's axis by a negligible r^2 / 8 times its curvature).
    keep = np.ones(len(pts), dtype=bool)
    fixed = np.zeros(len(pts), dtype=bool)
    for anchor in (start, end):
        if anchor is not None:
            c, n, r = anchor
            inward = -np.asarray(n, float)
            t = (pts - c) @ inward
            local = np.linalg.norm(pts - c, axis=1) < 2.0 * r + 2.0  # this end, not the far side
            keep &= ~(local & (t <= 0.0))
            near = local & (t < 0.5 * r) & keep
            pts[near] = c + t[near, None] * inward
            fixed |= near
    pts, fixed = pts[keep], fixed[keep]
    if start is not None:
        pts, fixed = np.vstack([start[0], pts]), np.concatenate([[True], fixed])
    if end is not None:
        pts, fixed = np.vstack([pts, end[0]]), np.concatenate([fixed, [True]])
    for _ in range(iterations):
        smooth = gaussian_filter1d(pts, 1.0, axis=0, mode="nearest")
        smooth[fixed] = pts[fixed]
        # Tangents from a stronger smoothing (6 mm), so a zigzag path cannot tilt the sections
        # into each other.
        tangent = np.gradient(gaussian_filter1d(pts, 3.0, axis=0, mode="nearest"), axis=0)
        tangent /= np.linalg.norm(tangent, axis=1)[:, None]
        # Within two radii of an open end, cut sections square to the end's axis: a section
        # tilted by a wandering path would cross the open boundary there.
        for anchor, sign in ((start, -1.0), (end, 1.0)):
            if anchor is not None:
                c, n, r = anchor
                near = np.linalg.norm(smooth - c, axis=1) < 2.0 * r + 2.0
                tangent[near] = sign * np.asarray(n, float)
        sections = [
            cross_section(c, n) if not f else Section(0.0, c, 0.0)
            for c, n, f in zip(smooth, tangent, fixed)
        ]
        r = np.array([s.radius for s in sections])
        med = np.array(
            [
                np.median(r[max(0, i - 5) : i + 6][r[max(0, i - 5) : i + 6] > 0])
                if np.any(r[max(0, i - 5) : i + 6] > 0)
                else 0.0
                for i in range(len(r))
            ]
        )
        offset = np.full(smooth.shape, np.nan)
        offset[fixed] = 0.0
        for i, (ri, cen, reach) in enumerate(sections):
            # Only the vessel's own section: about the local radius, round (not running into a
            # branch at an ostium), centred near the path.
            if (
                not fixed[i]
                and ri > 0
                and 0.8 * med[i] <= ri <= 1.2 * med[i]
                and reach < 1.15 * ri
                and np.linalg.norm(cen - smooth[i]) < 0.5 * ri
            ):
                offset[i] = cen - smooth[i]
        # Where no section could be used (an ostium), carry the neighbours' correction over.
        good = ~np.isnan(offset[:, 0])
        if good.any():
            idx = np.arange(len(offset))
            for k in range(3):
                offset[:, k] = np.interp(idx, idx[good], offset[good, k])
        else:
            offset[:] = 0.0
        new = smooth + offset
        pts = new
    pts = gaussian_filter1d(pts, 0.7, axis=0, mode="nearest")
    if start is not None:
        pts[0] = start[0]
    if end is not None:
        pts[-1] = end[0]
    out = resample(pts, step)
    return Centerline(out, inscribed_radius(mesh, out), arc_length(out))


def parent_centerline(aorta, cutter=None) -> Centerline:
    """The refined centerline of an opened aorta's main path, from the root inlet to the outlet
    (``aorta`` is an :class:`ssm_lib.geometry.ends.OpenedAorta`)."""
    ends = {e.role: e for e in aorta.ends if e.role in ("inlet", "outlet")}
    anchor = {k: (e.center, e.normal, e.radius) for k, e in ends.items()}
    return refine_centerline(
        aorta.mesh,
        aorta.main_path,
        start=anchor.get("inlet"),
        end=anchor.get("outlet"),
        cutter=cutter,
    )


# --------------------------------------------------------------------------- 3.10
def mesh_centerline_length(mesh, n_bins: int = 40) -> tuple[float, np.ndarray]:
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
