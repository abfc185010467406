"""Geodesic signed distance (GSDF) to the ostium boundaries on the filled parent (stage 06).

Two pieces, each usable alone (the geodesic solvers are :mod:`ssm_lib.geometry.geodesics`):

- :func:`membership`: inside an ostium (-1), on its boundary (0) or outside (+1), by point-in-polygon
  in the (xi, eta) plane, with each loop shifted away from the xi = +-pi seam.
- :func:`gsdf_fields` / :func:`with_gsdf`: the stage's per-sample work: ``gdf``, ``membership``,
  ``gsdf = membership * gdf`` (mm) with input checks that raise :class:`SampleError`, and the
  cross-check of membership against the mesh's ``patch`` field. :func:`negative_regions` counts the
  connected negative regions (one per ostium is expected).

Units are mm. Heavy libraries (pygeodesic, potpourri3d) are imported where they are used.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ssm_lib.errors import SampleError
from ssm_lib.geometry.geodesics import (
    METHODS,
    GeodesicDistance,
    _components,
    _unique_edges,
)
from ssm_lib.geometry.mesh import faces_array

TWO_PI = 2.0 * np.pi

__all__ = [
    "METHODS",
    "gsdf_fields",
    "membership",
    "negative_regions",
    "with_gsdf",
]


# --------------------------------------------------------------------------- mesh helpers


# --------------------------------------------------------------------------- membership
def _wrap(a):
    """Angle(s) into [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % TWO_PI - np.pi


def _unwrapped_polygon(xi_loop: np.ndarray) -> tuple[np.ndarray, float]:
    """The loop as a polygon in (xi, eta) with xi unwrapped along the loop, centred on xi = 0.

    Returns (u, shift): polygon xi ``u`` (centre of its xi extent at 0) and the shift to apply to
    the vertices' xi (``_wrap(xi - shift)``). Centring the extent puts the loop as far from the
    seam as it can be (margin pi - extent / 2 on both sides).

    Raises ValueError if the loop winds around the vessel (its xi changes by +-2 pi around it).
    """
    steps = _wrap(np.diff(np.r_[xi_loop, xi_loop[0]]))
    winding = steps.sum() / TWO_PI
    if abs(winding) > 0.5:
        raise ValueError(
            f"the loop winds {winding:+.0f} times around the vessel in xi: it is not "
            "an ostium boundary (an ostium does not encircle the parent)"
        )
    u = xi_loop[0] + np.r_[0.0, np.cumsum(steps[:-1])]
    shift = 0.5 * (u.min() + u.max())
    return u - shift, float(shift)


def _even_odd(x: np.ndarray, y: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon for points (x, y) and the closed polygon (px, py)."""
    inside = np.zeros(len(x), dtype=bool)
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    for x1, y1, x2, y2 in zip(px, py, qx, qy):
        crosses = (y1 > y) != (y2 > y)
        if not crosses.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < xint)
    return inside


def _inside_loop(xi: np.ndarray, eta: np.ndarray, loop: np.ndarray) -> tuple[np.ndarray, float]:
    """Vertices strictly inside one loop's (xi, eta) polygon (loop vertices not excluded)."""
    u, shift = _unwrapped_polygon(xi[loop])
    v = eta[loop]
    x = _wrap(xi - shift)
    inside = np.zeros(len(xi), dtype=bool)
    # A loop wider than 2 pi in unwrapped xi (a spiral that still closes) sticks out past the
    # seam: test the copies of each vertex at xi +- 2 pi as well.
    copies = [0.0]
    if u.max() >= np.pi:
        copies.append(TWO_PI)
    if u.min() < -np.pi:
        copies.append(-TWO_PI)
    box = (eta >= v.min()) & (eta <= v.max())
    for c in copies:
        xc = x + c
        cand = np.flatnonzero(box & (xc >= u.min()) & (xc <= u.max()) & ~inside)
        if len(cand):
            inside[cand] = _even_odd(xc[cand], eta[cand], u, v)
    return inside, shift


class _LoopError(ValueError):
    """A bad loop, with its position in the list (so callers can name its branch)."""

    def __init__(self, index: int, reason: str):
        self.index, self.reason = index, reason
        super().__init__(f"loop {index}: {reason}")


def _membership(
    xi: np.ndarray, eta: np.ndarray, loops: Sequence[np.ndarray]
) -> tuple[np.ndarray, list[int]]:
    """(membership int8 (n,), number of vertices strictly inside each loop)."""
    out = np.ones(len(xi), dtype=np.int8)
    on_loop = np.zeros(len(xi), dtype=bool)
    n_inside = []
    for i, lp in enumerate(loops):
        lp = np.asarray(lp).ravel()
        if len(lp) < 3:
            raise _LoopError(i, f"{len(lp)} vertices; a loop needs at least 3")
        if lp.dtype.kind not in "iu" or lp.min() < 0 or lp.max() >= len(xi):
            raise _LoopError(i, f"a vertex index out of range [0, {len(xi)})")
        try:
            inside, _ = _inside_loop(xi, eta, lp)
        except ValueError as exc:
            raise _LoopError(i, str(exc)) from None
        inside[lp] = False
        out[inside] = -1
        on_loop[lp] = True
        n_inside.append(int(inside.sum()))
    out[on_loop] = 0
    return out, n_inside


def membership(xi, eta, loops: Sequence[np.ndarray]) -> np.ndarray:
    """Ostium membership of every vertex by point-in-polygon in the (xi, eta) plane.

    Each loop is unwrapped in xi along its vertices and shifted so that its xi extent is centred
    on 0 (as far from the seam as it can be); a vertex is inside if its xi, wrapped into that
    shifted window (and, for a loop wider than 2 pi, its copies at +-2 pi), falls inside the
    polygon by the even-odd rule.

    Parameters
    ----------
    xi : array of shape (n_points,)
        Circumferential angle, radians, periodic (any range; wrapped into [-pi, pi)).
    eta : array of shape (n_points,)
        Axial coordinate.
    loops : sequence of int arrays of shape (n_i,)
        Each ostium boundary as vertex indices in loop order (closed).

    Returns
    -------
    int8 array of shape (n_points,)
        -1 inside an ostium, 0 on a loop (its vertices), +1 elsewhere.

    Raises
    ------
    ValueError
        If a loop has fewer than 3 vertices, an index out of range, or winds around the vessel.
    """
    xi = np.asarray(xi, dtype=np.float64).ravel()
    eta = np.asarray(eta, dtype=np.float64).ravel()
    if xi.shape != eta.shape:
        raise ValueError(f"xi and eta differ in length: {xi.shape} vs {eta.shape}")
    return _membership(xi, eta, loops)[0]


def negative_regions(mesh, membership: np.ndarray) -> int:
    """Number of connected regions of ``membership == -1`` over the mesh's edges.

    A filled parent with one interior patch vertex or more per ostium gives one region per loop
    (a hole filled without interior vertices gives none).
    """
    m = np.asarray(membership).ravel()
    if len(m) != mesh.n_points:
        raise ValueError(f"membership has {len(m)} values for {mesh.n_points} points")
    neg = np.flatnonzero(m == -1)
    if len(neg) == 0:
        return 0
    e = _unique_edges(faces_array(mesh))
    e = e[(m[e[:, 0]] == -1) & (m[e[:, 1]] == -1)]
    idx = np.full(len(m), -1, dtype=np.int64)
    idx[neg] = np.arange(len(neg))
    g = coo_matrix(
        (np.ones(len(e), dtype=np.int8), (idx[e[:, 0]], idx[e[:, 1]])), shape=(len(neg),) * 2
    )
    return int(connected_components(g, directed=False)[0])


# --------------------------------------------------------------------------- the stage's work
def _fail(sample: str, problem: str, hint: str = "") -> SampleError:
    return SampleError(sample, problem, hint)


def _checked_inputs(mesh, loops, sample: str):
    """Validate the stage-04 contract; return (points, faces, xi, eta, patch or None, loops)."""
    if mesh is None or mesh.n_points == 0:
        raise _fail(sample, "the mesh is empty")
    if mesh.n_verts or mesh.n_lines or mesh.n_strips or not mesh.is_all_triangles:
        raise _fail(
            sample,
            "the mesh has cells other than triangles",
            "triangulate it (mesh.triangulate()) before stage gsdf",
        )
    pts = np.asarray(mesh.points, dtype=np.float64)
    faces = faces_array(mesh)
    if len(faces) == 0:
        raise _fail(sample, "the mesh has no triangles")
    if not np.isfinite(pts).all():
        raise _fail(
            sample,
            f"{int((~np.isfinite(pts)).any(axis=1).sum())} vertices have NaN or "
            "infinite coordinates",
            "repair or re-run the earlier stages for this sample",
        )
    fields = {}
    for name in ("xi", "eta"):
        if name not in mesh.point_data:
            raise _fail(
                sample,
                f"the mesh has no point field {name!r}",
                "run stage parameterize (and scale) first: gsdf needs (xi, eta) per vertex",
            )
        a = np.asarray(mesh.point_data[name], dtype=np.float64).ravel()
        if len(a) != mesh.n_points:
            raise _fail(
                sample, f"point field {name!r} has {len(a)} values for {mesh.n_points} points"
            )
        if not np.isfinite(a).all():
            raise _fail(
                sample,
                f"point field {name!r} has {int((~np.isfinite(a)).sum())} NaN or infinite values",
                "the parameterization failed on those vertices",
            )
        fields[name] = a
    patch = None
    if "patch" in mesh.point_data:
        patch = np.asarray(mesh.point_data["patch"]).ravel().astype(bool)
    if loops is None or len(loops) == 0:
        raise _fail(
            sample,
            "no ostium loops were given",
            "stage gsdf measures the distance to the branch ostia; check stage branches",
        )
    out = []
    for lp in loops:
        branch = getattr(lp, "branch", "?")
        v = np.asarray(getattr(lp, "vertices", lp)).ravel()
        if v.size and v.dtype.kind not in "iu":
            raise _fail(
                sample, f"ostium loop {branch}: vertex indices have dtype {v.dtype}, not integers"
            )
        if len(v) < 3:
            raise _fail(sample, f"ostium loop {branch} has {len(v)} vertices; at least 3 needed")
        if v.min() < 0 or v.max() >= mesh.n_points:
            raise _fail(
                sample,
                f"ostium loop {branch} has a vertex index out of range "
                f"[0, {mesh.n_points}): {int(v.min())}..{int(v.max())}",
                "the loops belong to another mesh (or an older version of it)",
            )
        p = getattr(lp, "points", None)
        if p is not None:
            p = np.asarray(p, dtype=np.float64)
            if p.shape != (len(v), 3) or not np.allclose(p, pts[v], atol=1e-6, rtol=0):
                raise _fail(
                    sample,
                    f"ostium loop {branch}: its points are not the mesh's points "
                    "at its vertex indices",
                    "the loops belong to another mesh (or an older version of it)",
                )
        out.append((str(branch), v.astype(np.int64)))
    return pts, faces, fields["xi"], fields["eta"], patch, out


def gsdf_fields(
    mesh,
    loops,
    method: str = "exact",
    sample: str = "",
    *,
    band: float = 20.0,
    extrapolate: bool = True,
    edge_samples: int = 3,
    t_coef: float = 1.0,
    use_robust: bool = False,
    max_disagreement: float = 0.02,
) -> dict[str, Any]:
    """GDF, membership and GSDF of one sample's filled parent.

    Parameters
    ----------
    mesh : pyvista.PolyData
        The filled parent (triangles, mm) with point fields ``xi`` (radians, periodic), ``eta``
        and, optionally, ``patch`` (1 on the vertices that fill an ostium hole).
    loops : sequence of ssm_lib.io.dataset.OstiumLoop
        The ostium boundaries (``vertices`` in loop order into ``mesh``; ``points``, if given,
        must equal ``mesh.points[vertices]``).
    method : {"exact", "heat", "hybrid"}
        See :class:`GeodesicDistance`; ``band``, ``extrapolate``, ``t_coef`` and ``use_robust``
        are its options, ``edge_samples`` that of :meth:`GeodesicDistance.distance_to_loops`.
    sample : str
        Sample id for errors (default: the first loop's ``sample``).
    max_disagreement : float
        Largest tolerated fraction of vertices on which the (xi, eta) membership and the mesh's
        ``patch`` field disagree (inside by one and not by the other), relative to the vertices
        inside by either. Above it, a :class:`SampleError`.

    Returns
    -------
    dict
        ``gdf``: float64 (n_points,), geodesic distance (mm) to the nearest ostium boundary;
        ``membership``: int8 (n_points,), -1 inside, 0 on a loop, +1 outside; ``gsdf``: float64
        (n_points,), ``membership * gdf`` (mm); ``info``: dict with ``method``, ``seconds``
        (distance), ``seconds_total``, ``n_loops``, ``n_sources`` (loop vertices), ``branches``,
        ``n_inside`` (per loop), ``negative_regions``, ``disagreements`` (``count`` =
        ``patch_outside`` (patch vertices not inside) + ``wall_inside`` (other vertices inside),
        and ``fraction``; all None without a ``patch`` field), ``exact_within`` (mm: the hybrid's
        proven exact band; inf for exact, None for heat) and the options used.

    Raises
    ------
    SampleError
        (stage ``gsdf``, naming the sample) on bad input (no loops, a loop index out of range or
        from another mesh, missing or NaN xi/eta, NaN points, non-triangle cells, a loop that
        winds around the vessel), a vertex the geodesic cannot reach (a piece without an
        ostium), or membership disagreeing with ``patch`` on more than ``max_disagreement``.
    """
    t0 = time.perf_counter()
    if not sample:
        sample = str(getattr(loops[0], "sample", "")) if loops is not None and len(loops) else ""
    if method not in METHODS:
        raise _fail(sample, f"unknown geodesic method {method!r}", f"use one of {METHODS}")
    pts, faces, xi, eta, patch, named = _checked_inputs(mesh, loops, sample)
    vloops = [v for _, v in named]

    try:
        memb, n_inside = _membership(xi, eta, vloops)
    except _LoopError as exc:
        raise _fail(
            sample,
            f"ostium loop {named[exc.index][0]}: {exc.reason}",
            "check the loop and the (xi, eta) parameterization near it",
        ) from None

    disagreements: dict[str, Any] = {
        "count": None,
        "patch_outside": None,
        "wall_inside": None,
        "fraction": None,
    }
    if patch is not None:
        if len(patch) != len(pts):
            raise _fail(
                sample, f"point field 'patch' has {len(patch)} values for {len(pts)} points"
            )
        on_loop = memb == 0
        neg = memb == -1
        p_out = int((patch & ~neg & ~on_loop).sum())
        w_in = int((~patch & neg).sum())
        union = int(((patch & ~on_loop) | neg).sum())
        frac = (p_out + w_in) / union if union else 0.0
        disagreements = {
            "count": p_out + w_in,
            "patch_outside": p_out,
            "wall_inside": w_in,
            "fraction": frac,
        }
        if frac > max_disagreement:
            raise _fail(
                sample,
                f"ostium membership in (xi, eta) disagrees with the mesh's filled "
                f"patches on {p_out + w_in} vertices ({100 * frac:.1f} % of {union}; "
                f"{p_out} patch vertices outside every loop, {w_in} wall vertices inside "
                "one)",
                "the (xi, eta) map folds near an ostium or the loops do not match "
                "the holes: check stages parameterize and branches for this sample",
            )

    # Cheap before the expensive part: every connected piece must hold an ostium.
    labels = _components(len(pts), faces)
    lost = ~np.isin(labels, labels[np.concatenate(vloops)])
    if lost.any():
        raise _fail(
            sample,
            f"{int(lost.sum())} vertices cannot be reached from any ostium loop "
            f"(the mesh has {int(labels.max()) + 1} connected pieces, or vertices in no "
            "triangle)",
            "keep the parent's main component only (stage parent)",
        )

    t1 = time.perf_counter()
    try:
        solver = GeodesicDistance(
            pts,
            faces,
            method,
            band=band,
            extrapolate=extrapolate,
            t_coef=t_coef,
            use_robust=use_robust,
        )
        gdf = solver.distance_to_loops(vloops, edge_samples=edge_samples)
    except ValueError as exc:
        raise _fail(sample, f"geodesic distance failed: {exc}") from None
    t2 = time.perf_counter()
    bad = ~np.isfinite(gdf)
    if bad.any():  # the solver could not propagate there (e.g. across a non-manifold vertex)
        raise _fail(
            sample,
            f"{int(bad.sum())} vertices cannot be reached from any ostium loop "
            f"by the {method} geodesic",
            "check the mesh for non-manifold vertices",
        )
    gsdf = memb.astype(np.float64) * gdf
    info = {
        "method": method,
        "seconds": t2 - t1,
        "seconds_total": time.perf_counter() - t0,
        "n_loops": len(named),
        "n_sources": len(np.unique(np.concatenate(vloops))),
        "branches": [b for b, _ in named],
        "n_inside": n_inside,
        "negative_regions": negative_regions(mesh, memb),
        "exact_within": (float("inf") if method == "exact" else solver.exact_within_),
        "disagreements": disagreements,
        "options": {
            "band": float(band),
            "extrapolate": bool(extrapolate),
            "edge_samples": int(edge_samples),
            "t_coef": float(t_coef),
            "use_robust": bool(use_robust),
            "max_disagreement": float(max_disagreement),
        },
    }
    return {"gdf": gdf, "membership": memb, "gsdf": gsdf, "info": info}


def with_gsdf(mesh, fields: dict[str, Any]):
    """A copy of ``mesh`` with the point fields ``gdf``, ``membership`` and ``gsdf`` of
    :func:`gsdf_fields` added (``with_gsdf(mesh, gsdf_fields(mesh, loops))``)."""
    out = mesh.copy(deep=True)
    for name in ("gdf", "membership", "gsdf"):
        a = np.asarray(fields[name])
        if len(a) != out.n_points:
            raise ValueError(f"field {name!r} has {len(a)} values for {out.n_points} points")
        out.point_data[name] = a
    return out
