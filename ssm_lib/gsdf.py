"""Geodesic signed distance (GSDF) to the ostium boundaries on the filled parent (stage 05).

Three pieces, each usable alone:

- :class:`GeodesicDistance` (and the one-call :func:`geodesic_distance`): geodesic distance on a
  triangle surface from source vertices or from closed vertex loops, built once per mesh and queried
  many times. Methods: ``"exact"`` (pygeodesic, Mitchell-Mount-Papadimitriou as implemented by
  Kirsanov), ``"heat"`` (potpourri3d's heat method, fast and approximate) and ``"hybrid"`` (exact
  up to ``band`` mm from the sources, where the sign and the zero level set are decided, with a
  proof that no vertex in the band was missed; beyond it fast marching seeded with those exact
  values, Richardson-extrapolated from the mesh and its midpoint subdivision). Only ``"exact"``
  is exact everywhere; ``"hybrid"`` is exact in the band (bit-identical to ``"exact"`` there) and
  approximate beyond it (on a 52k-vertex aorta: 0.04 mm median, 0.3 mm max error).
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

STAGE = "gsdf"
METHODS = ("exact", "heat", "hybrid")
TWO_PI = 2.0 * np.pi

__all__ = [
    "METHODS",
    "GeodesicDistance",
    "geodesic_distance",
    "gsdf_fields",
    "membership",
    "negative_regions",
    "with_gsdf",
]


# --------------------------------------------------------------------------- mesh helpers
def _faces_of(mesh) -> np.ndarray:
    if mesh.n_cells == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return np.asarray(mesh.faces).reshape(-1, 4)[:, 1:].astype(np.int64)


def _unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges (n_edge, 2), each once, smaller index first."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])  # a 1-D sort: much faster than unique(axis=0)
    return np.c_[key // n, key % n]


def _components(n_points: int, faces: np.ndarray) -> np.ndarray:
    """Connected-component label of each vertex over the faces' edges (isolated vertices alone)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    g = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n_points,) * 2)
    return connected_components(g, directed=False)[1]


def _subdivide(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint subdivision: the same piecewise-linear surface, edges halved, the original
    vertices first (same indices), four similar triangles per triangle (same orientation)."""
    n = len(points)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    key = e[:, 0] * n + e[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    mid = n + inv.reshape(3, -1).T  # columns: midpoints of edges 01, 12, 20
    pts = np.vstack([points, 0.5 * (points[uniq // n] + points[uniq % n])])
    a, b, c = faces.T
    ab, bc, ca = mid.T
    tri = np.vstack([np.c_[a, ab, ca], np.c_[ab, b, bc], np.c_[ca, bc, c], np.c_[ab, bc, ca]])
    return pts, tri


def _split_loop_edges(points: np.ndarray, faces: np.ndarray, loops: Sequence[np.ndarray],
                      k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Put ``k`` evenly spaced extra vertices on every loop edge that is a mesh edge.

    Each triangle touching such an edge is re-triangulated as a fan around its centroid, so the
    surface (and every geodesic distance on it) is unchanged; the original vertices keep their
    indices. Returns (points, faces, ids of the new edge vertices).
    """
    n = len(points)
    fe = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fkey = np.minimum(fe[:, 0], fe[:, 1]) * n + np.maximum(fe[:, 0], fe[:, 1])
    lk = []
    for lp in loops:
        a, b = lp, np.roll(lp, -1)
        lk.append(np.minimum(a, b) * n + np.maximum(a, b))
    lkey = np.unique(np.concatenate(lk)) if lk else np.zeros(0, np.int64)
    lkey = lkey[np.isin(lkey, fkey)]
    if k <= 0 or len(lkey) == 0:
        return points, faces, np.zeros(0, dtype=np.int64)
    lo, hi = lkey // n, lkey % n
    s = np.arange(1, k + 1) / (k + 1)
    new_pts = points[lo, None, :] + s[None, :, None] * (points[hi] - points[lo])[:, None, :]
    new_ids = n + np.arange(len(lkey) * k).reshape(len(lkey), k)  # ordered from lo to hi
    slot = {int(key): i for i, key in enumerate(lkey)}
    hit = np.isin(fkey, lkey).reshape(3, -1).any(axis=0)
    affected = np.flatnonzero(hit)
    extra_pts = [new_pts.reshape(-1, 3)]
    fans = []
    next_id = n + len(lkey) * k
    for f in affected:
        ring = []
        for c in range(3):
            a, b = int(faces[f, c]), int(faces[f, (c + 1) % 3])
            ring.append(a)
            i = slot.get(min(a, b) * n + max(a, b))
            if i is not None:
                ring.extend(new_ids[i] if a < b else new_ids[i][::-1])
        centre = next_id
        next_id += 1
        extra_pts.append(points[faces[f]].mean(axis=0)[None])
        fans.extend([centre, ring[j], ring[(j + 1) % len(ring)]] for j in range(len(ring)))
    keep = np.ones(len(faces), bool)
    keep[affected] = False
    pts = np.vstack([points, *extra_pts])
    tri = np.vstack([faces[keep], np.asarray(fans, dtype=np.int64)])
    return pts, tri, new_ids.ravel()


# --------------------------------------------------------------------------- distance
class GeodesicDistance:
    """Geodesic distance on one triangle surface from source vertices or closed vertex loops.

    The solvers are built at the first query that needs them and reused by later queries (one
    build per mesh, any number of source sets).

    Parameters
    ----------
    points : array of shape (n_points, 3)
        Vertex coordinates, mm.
    faces : int array of shape (n_faces, 3)
        Triangles (indices into ``points``). A vertex in no triangle, or in a connected piece
        without a source, gets ``inf``.
    method : {"exact", "heat", "hybrid"}
        ``"exact"``: pygeodesic's exact algorithm (the reference; about 3.5-4 s for 52k vertices).
        ``"heat"``: potpourri3d's heat method (about 0.5 s with its factorisation; errors of
        about 0.6 mm median, a few mm max, and not exactly 0 at the sources: it is clipped at 0
        and the sources are set to 0). ``"hybrid"``: the exact algorithm run until every vertex
        within ``band`` mm of the sources is provably final (bit-identical to ``"exact"`` there),
        fast marching seeded with those exact values beyond (see ``extrapolate``).
    band : float
        Hybrid only: the distance (mm) within which the result is exact.
    extrapolate : bool
        Hybrid only: beyond the band, ``2 * d_fine - d_coarse`` from fast marching on the mesh and
        on its midpoint subdivision (the same surface; fast marching's first-order errors cancel),
        instead of the mesh's fast marching alone (faster, about 5-10 x larger error).
    t_coef : float
        Heat only: the heat method's time step as a multiple of the mean edge length squared.
    use_robust : bool
        Heat only: potpourri3d's intrinsic Delaunay refinement (measured less accurate on the
        real aorta, hence off).

    Raises
    ------
    ValueError
        If the arrays have the wrong shape, hold NaN or out-of-range indices, or an option is
        invalid.
    """

    def __init__(self, points, faces, method: str = "exact", *, band: float = 20.0,
                 extrapolate: bool = True, t_coef: float = 1.0, use_robust: bool = False):
        pts = np.asarray(points, dtype=np.float64)
        tri = np.asarray(faces)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must have shape (n_points, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"points hold {int((~np.isfinite(pts)).any(axis=1).sum())} "
                             "non-finite vertices")
        if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0 or tri.dtype.kind not in "iu":
            raise ValueError(f"faces must be an int array of shape (n_faces, 3), got "
                             f"{tri.shape} {tri.dtype}")
        if tri.min() < 0 or tri.max() >= len(pts):
            raise ValueError(f"face indices out of range [0, {len(pts)})")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if not band > 0:
            raise ValueError(f"band must be > 0 mm, got {band}")
        if not t_coef > 0:
            raise ValueError(f"t_coef must be > 0, got {t_coef}")
        self.points = pts
        self.faces = tri.astype(np.int64)
        self.method = method
        self.band = float(band)
        self.extrapolate = bool(extrapolate)
        self.t_coef = float(t_coef)
        self.use_robust = bool(use_robust)
        self._cache: dict[Any, Any] = {}
        #: after a hybrid query: the distance (mm) below which the result is provably exact
        self.exact_within_: float | None = None

    @property
    def n_points(self) -> int:
        return len(self.points)

    # -- the part of the mesh a query runs on ----------------------------------------------------
    def _labels(self) -> np.ndarray:
        """Connected piece of each vertex; -1 for a vertex in no triangle."""
        if "labels" not in self._cache:
            lab = _components(self.n_points, self.faces)
            used = np.zeros(self.n_points, bool)
            used[self.faces.ravel()] = True
            lab[~used] = -1
            self._cache["labels"] = lab
        return self._cache["labels"]

    def _submesh(self, src: np.ndarray):
        """The pieces holding a source, as (points, faces, new->old ids, old->new ids): the
        solvers see no vertex they cannot reach (pygeodesic misreports those, potpourri3d
        refuses vertices in no triangle)."""
        labels = self._labels()
        pieces = tuple(np.unique(labels[src]).tolist())
        key = ("sub", pieces)
        if key not in self._cache:
            keep = np.isin(labels, pieces)
            old = np.flatnonzero(keep)
            new = np.full(self.n_points, -1, dtype=np.int64)
            new[old] = np.arange(len(old))
            tri = new[self.faces[keep[self.faces[:, 0]]]]
            self._cache[key] = (self.points[old], tri, old, new)
        return key, self._cache[key]

    def _solver(self, key, kind: str, build):
        if (kind, key) not in self._cache:
            try:
                self._cache[kind, key] = build()
            except RuntimeError as exc:
                raise ValueError(f"{kind} could not be set up on this mesh: {exc} (it needs a "
                                 "manifold triangle surface)") from None
        return self._cache[kind, key]

    # -- queries -----------------------------------------------------------------------------
    def _check_sources(self, sources) -> np.ndarray:
        src = np.unique(np.asarray(sources).ravel())
        if src.size == 0:
            raise ValueError("no source vertices")
        if src.dtype.kind not in "iu":
            raise ValueError(f"source vertices must be integers, got dtype {src.dtype}")
        if src.min() < 0 or src.max() >= self.n_points:
            raise ValueError(f"source vertex out of range [0, {self.n_points}): "
                             f"{int(src.min())}..{int(src.max())}")
        if (self._labels()[src] < 0).any():
            raise ValueError("a source vertex is in no triangle")
        return src.astype(np.int64)

    def distance(self, sources) -> np.ndarray:
        """Geodesic distance (mm) from the nearest of the ``sources`` (vertex indices).

        Returns
        -------
        ndarray of shape (n_points,)
            0 at the sources, ``inf`` where no source can be reached.
        """
        return self._query(self._check_sources(sources), [], 0)

    def distance_to_loops(self, loops: Sequence[np.ndarray], edge_samples: int = 3) -> np.ndarray:
        """Geodesic distance (mm) from the nearest closed polyline of ``loops``.

        Parameters
        ----------
        loops : sequence of int arrays of shape (n_i,)
            Vertex indices in loop order; each loop is closed (last vertex joins the first).
        edge_samples : int
            Exact and hybrid: extra source points placed evenly on each loop edge that is a mesh
            edge (the mesh is split there; the surface is unchanged). With vertex sources only,
            a point at distance r from the middle of an edge of length s is given
            ``sqrt(r**2 + s**2 / 4)`` instead of r (0.12 mm for r = s = 1 mm); with k samples the
            gap shrinks to s / (k + 1). The heat method uses the vertices only.

        Returns
        -------
        ndarray of shape (n_points,)
        """
        loops = [np.asarray(lp).ravel().astype(np.int64) for lp in loops]
        src = self._check_sources(np.concatenate(loops) if loops else [])
        return self._query(src, loops, int(edge_samples))

    def _query(self, src: np.ndarray, loops: list[np.ndarray], edge_samples: int) -> np.ndarray:
        key, (pts, tri, old, new) = self._submesh(src)
        csrc = new[src]
        cloops = [new[lp] for lp in loops]
        if self.method == "heat":
            d = self._heat(key, pts, tri, csrc)
        elif self.method == "exact":
            d = self._exact(key, pts, tri, csrc, cloops, edge_samples)
        else:
            d = self._hybrid(key, pts, tri, csrc, cloops, edge_samples)
        out = np.full(self.n_points, np.inf)
        out[old] = d
        out[src] = 0.0
        return out

    def _augmented(self, key, pts, tri, src, loops, edge_samples):
        """(solver key, points, faces, all source ids) with the loop edges sampled, if asked."""
        if loops and edge_samples > 0:
            apts, atri, extra = _split_loop_edges(pts, tri, loops, edge_samples)
            if len(extra):
                return None, apts, atri, np.concatenate([src, extra])
        return key, pts, tri, src

    def _run_exact(self, skey, pts, tri, src, targets, max_distance):
        from pygeodesic import geodesic

        def build():
            return geodesic.PyGeodesicAlgorithmExact(pts, tri.astype(np.int32))

        alg = build() if skey is None else self._solver(skey, "pygeodesic", build)
        try:
            d, _ = alg.geodesicDistances(src.astype(np.int32), targets, float(max_distance))
        except OverflowError:  # pygeodesic read the source of a vertex it never reached
            d = None
        if d is None:  # pygeodesic prints its error and returns None
            raise ValueError("pygeodesic failed on this mesh (non-manifold or degenerate "
                             "triangles?)")
        return np.asarray(d, dtype=np.float64)

    def _exact(self, key, pts, tri, src, loops, edge_samples):
        skey, apts, atri, asrc = self._augmented(key, pts, tri, src, loops, edge_samples)
        return self._run_exact(skey, apts, atri, asrc, None, np.inf)[:len(pts)]

    def _exact_band(self, key, pts, tri, src, loops, edge_samples):
        """Exact distances on a set of vertices that provably holds every vertex within
        ``band``; inf elsewhere. Returns (d, bound): d is exact where finite, and every vertex
        with distance below ``bound`` (>= band) is finite.

        pygeodesic must only be asked for vertices it reaches, so the targets are the vertices
        whose graph (Dijkstra) distance g, an upper bound of the geodesic distance d, is at most
        M, and the propagation runs to M. Two lower bounds of d prove which vertices are all in:
        the straight-line distance e <= d, and, for a vertex outside the targets, d(t) - (longest
        edge) at the target corners t of the triangles a path to it must enter. M is first
        1.2 band + 2 edges (graph distances on a triangulation overestimate by a few percent);
        if that proves too little, M = max g over {e <= band + edge}, which proves the band.
        """
        from scipy.sparse.csgraph import dijkstra
        from scipy.spatial import cKDTree

        skey, apts, atri, asrc = self._augmented(key, pts, tri, src, loops, edge_samples)
        edges = _unique_edges(atri)
        w = np.linalg.norm(apts[edges[:, 0]] - apts[edges[:, 1]], axis=1)
        g = coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(len(apts),) * 2).tocsr()
        graph = dijkstra(g, directed=False, indices=asrc, min_only=True)[:len(pts)]
        straight = cKDTree(apts[asrc]).query(pts)[0]
        e0 = _unique_edges(tri)
        h = float(np.linalg.norm(pts[e0[:, 0]] - pts[e0[:, 1]], axis=1).max())
        sure = float(graph[straight <= self.band + h].max())
        tries = [m for m in (1.2 * self.band + 2 * h,) if m < sure] + [sure]
        for m in tries:
            targets = np.flatnonzero(graph <= m)
            d = np.full(len(pts), np.inf)
            d[targets] = self._run_exact(skey, apts, atri, asrc, targets.astype(np.int32),
                                         m * (1 + 1e-9) + 1e-9)
            inside = np.isfinite(d)
            if inside.all():
                return d, np.inf
            mixed = tri[inside[tri].any(axis=1) & ~inside[tri].all(axis=1)]
            corners = mixed[inside[mixed]]
            bound = max(float(d[corners].min()) - h if len(corners) else -np.inf,
                        float(straight[~inside].min()))
            if bound >= self.band:
                break
        return d, bound

    def _heat(self, key, pts, tri, src):
        import potpourri3d as pp3d

        solver = self._solver(key, "the heat method", lambda: pp3d.MeshHeatMethodDistanceSolver(
            pts, tri, t_coef=self.t_coef, use_robust=self.use_robust))
        d = np.asarray(solver.compute_distance_multisource(src.tolist()), dtype=np.float64)
        # potpourri3d shifts the result to a zero mean over the sources, so some are negative.
        return np.maximum(d.ravel(), 0.0)

    def _hybrid(self, key, pts, tri, src, loops, edge_samples):
        import potpourri3d as pp3d

        d, bound = self._exact_band(key, pts, tri, src, loops, edge_samples)
        self.exact_within_ = bound
        known = np.isfinite(d)
        if known.all():
            return d
        seed = np.flatnonzero(known)
        curves = [[(int(i), []) for i in seed]]
        vals = [d[seed].tolist()]
        fmm = self._solver(key, "fast marching",
                           lambda: pp3d.MeshFastMarchingDistanceSolver(pts, tri))
        far = np.asarray(fmm.compute_distance(curves, vals, False), dtype=np.float64).ravel()
        if self.extrapolate:
            def build_fine():
                return pp3d.MeshFastMarchingDistanceSolver(*_subdivide(pts, tri))

            fine_solver = self._solver(key, "fast marching (subdivided)", build_fine)
            fine = np.asarray(fine_solver.compute_distance(curves, vals, False),
                              dtype=np.float64).ravel()[:len(pts)]
            far = 2.0 * fine - far
        out = d.copy()
        # Outside the proven band the exact distance is at least the bound: keep that certainty.
        out[~known] = np.maximum(far[~known], bound)
        return out


def geodesic_distance(points, faces, sources, method: str = "exact", **options) -> np.ndarray:
    """One call: geodesic distance (mm), shape (n_points,), from the nearest source vertex.

    ``options`` are those of :class:`GeodesicDistance`. Build the class yourself to query one mesh
    several times.
    """
    return GeodesicDistance(points, faces, method, **options).distance(sources)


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
        raise ValueError(f"the loop winds {winding:+.0f} times around the vessel in xi: it is not "
                         "an ostium boundary (an ostium does not encircle the parent)")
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


def _membership(xi: np.ndarray, eta: np.ndarray, loops: Sequence[np.ndarray]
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
    e = _unique_edges(_faces_of(mesh))
    e = e[(m[e[:, 0]] == -1) & (m[e[:, 1]] == -1)]
    idx = np.full(len(m), -1, dtype=np.int64)
    idx[neg] = np.arange(len(neg))
    g = coo_matrix((np.ones(len(e), dtype=np.int8), (idx[e[:, 0]], idx[e[:, 1]])),
                   shape=(len(neg),) * 2)
    return int(connected_components(g, directed=False)[0])


# --------------------------------------------------------------------------- the stage's work
def _fail(sample: str, problem: str, hint: str = "") -> SampleError:
    return SampleError(sample, STAGE, problem, hint)


def _checked_inputs(mesh, loops, sample: str):
    """Validate the stage-04 contract; return (points, faces, xi, eta, patch or None, loops)."""
    if mesh is None or mesh.n_points == 0:
        raise _fail(sample, "the mesh is empty")
    if mesh.n_verts or mesh.n_lines or mesh.n_strips or not mesh.is_all_triangles:
        raise _fail(sample, "the mesh has cells other than triangles",
                    "triangulate it (mesh.triangulate()) before stage gsdf")
    pts = np.asarray(mesh.points, dtype=np.float64)
    faces = _faces_of(mesh)
    if len(faces) == 0:
        raise _fail(sample, "the mesh has no triangles")
    if not np.isfinite(pts).all():
        raise _fail(sample, f"{int((~np.isfinite(pts)).any(axis=1).sum())} vertices have NaN or "
                    "infinite coordinates", "repair or re-run the earlier stages for this sample")
    fields = {}
    for name in ("xi", "eta"):
        if name not in mesh.point_data:
            raise _fail(sample, f"the mesh has no point field {name!r}",
                        "run stage parameterize (and scale) first: gsdf needs (xi, eta) per vertex")
        a = np.asarray(mesh.point_data[name], dtype=np.float64).ravel()
        if len(a) != mesh.n_points:
            raise _fail(sample, f"point field {name!r} has {len(a)} values for {mesh.n_points} "
                        "points")
        if not np.isfinite(a).all():
            raise _fail(sample, f"point field {name!r} has {int((~np.isfinite(a)).sum())} NaN or "
                        "infinite values", "the parameterization failed on those vertices")
        fields[name] = a
    patch = None
    if "patch" in mesh.point_data:
        patch = np.asarray(mesh.point_data["patch"]).ravel().astype(bool)
    if loops is None or len(loops) == 0:
        raise _fail(sample, "no ostium loops were given",
                    "stage gsdf measures the distance to the branch ostia; check stage branches")
    out = []
    for lp in loops:
        branch = getattr(lp, "branch", "?")
        v = np.asarray(getattr(lp, "vertices", lp)).ravel()
        if v.size and v.dtype.kind not in "iu":
            raise _fail(sample, f"ostium loop {branch}: vertex indices have dtype {v.dtype}, not "
                        "integers")
        if len(v) < 3:
            raise _fail(sample, f"ostium loop {branch} has {len(v)} vertices; at least 3 needed")
        if v.min() < 0 or v.max() >= mesh.n_points:
            raise _fail(sample, f"ostium loop {branch} has a vertex index out of range "
                        f"[0, {mesh.n_points}): {int(v.min())}..{int(v.max())}",
                        "the loops belong to another mesh (or an older version of it)")
        p = getattr(lp, "points", None)
        if p is not None:
            p = np.asarray(p, dtype=np.float64)
            if p.shape != (len(v), 3) or not np.allclose(p, pts[v], atol=1e-6, rtol=0):
                raise _fail(sample, f"ostium loop {branch}: its points are not the mesh's points "
                            "at its vertex indices", "the loops belong to another mesh (or an "
                            "older version of it)")
        out.append((str(branch), v.astype(np.int64)))
    return pts, faces, fields["xi"], fields["eta"], patch, out


def gsdf_fields(mesh, loops, method: str = "exact", sample: str = "", *, band: float = 20.0,
                extrapolate: bool = True, edge_samples: int = 3, t_coef: float = 1.0,
                use_robust: bool = False, max_disagreement: float = 0.02) -> dict[str, Any]:
    """GDF, membership and GSDF of one sample's filled parent.

    Parameters
    ----------
    mesh : pyvista.PolyData
        The filled parent (triangles, mm) with point fields ``xi`` (radians, periodic), ``eta``
        and, optionally, ``patch`` (1 on the vertices that fill an ostium hole).
    loops : sequence of ssm_lib.dataset.OstiumLoop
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
        raise _fail(sample, f"ostium loop {named[exc.index][0]}: {exc.reason}",
                    "check the loop and the (xi, eta) parameterization near it") from None

    disagreements: dict[str, Any] = {"count": None, "patch_outside": None, "wall_inside": None,
                                     "fraction": None}
    if patch is not None:
        if len(patch) != len(pts):
            raise _fail(sample, f"point field 'patch' has {len(patch)} values for {len(pts)} "
                        "points")
        on_loop = memb == 0
        neg = memb == -1
        p_out = int((patch & ~neg & ~on_loop).sum())
        w_in = int((~patch & neg).sum())
        union = int(((patch & ~on_loop) | neg).sum())
        frac = (p_out + w_in) / union if union else 0.0
        disagreements = {"count": p_out + w_in, "patch_outside": p_out, "wall_inside": w_in,
                         "fraction": frac}
        if frac > max_disagreement:
            raise _fail(sample, f"ostium membership in (xi, eta) disagrees with the mesh's filled "
                        f"patches on {p_out + w_in} vertices ({100 * frac:.1f} % of {union}; "
                        f"{p_out} patch vertices outside every loop, {w_in} wall vertices inside "
                        "one)", "the (xi, eta) map folds near an ostium or the loops do not match "
                        "the holes: check stages parameterize and branches for this sample")

    # Cheap before the expensive part: every connected piece must hold an ostium.
    labels = _components(len(pts), faces)
    lost = ~np.isin(labels, labels[np.concatenate(vloops)])
    if lost.any():
        raise _fail(sample, f"{int(lost.sum())} vertices cannot be reached from any ostium loop "
                    f"(the mesh has {int(labels.max()) + 1} connected pieces, or vertices in no "
                    "triangle)", "keep the parent's main component only (stage parent)")

    t1 = time.perf_counter()
    try:
        solver = GeodesicDistance(pts, faces, method, band=band, extrapolate=extrapolate,
                                  t_coef=t_coef, use_robust=use_robust)
        gdf = solver.distance_to_loops(vloops, edge_samples=edge_samples)
    except ValueError as exc:
        raise _fail(sample, f"geodesic distance failed: {exc}") from None
    t2 = time.perf_counter()
    bad = ~np.isfinite(gdf)
    if bad.any():  # the solver could not propagate there (e.g. across a non-manifold vertex)
        raise _fail(sample, f"{int(bad.sum())} vertices cannot be reached from any ostium loop "
                    f"by the {method} geodesic", "check the mesh for non-manifold vertices")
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
        "options": {"band": float(band), "extrapolate": bool(extrapolate),
                    "edge_samples": int(edge_samples), "t_coef": float(t_coef),
                    "use_robust": bool(use_robust), "max_disagreement": float(max_disagreement)},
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


# ------------------------------------------------------------------------- stage 05
PARAMETERS = {  # the stage's parameters with defaults (the notebook's parameters cell agrees)
    "method": "exact",  # "exact" (pygeodesic), "heat" (potpourri3d) or "hybrid"
    "edge_samples": 3,  # extra sources on each loop edge (0: the loop vertices only)
}


def gsdf_job(job):
    """One sample of stage 05: (sample, scaled parent, [OstiumLoop], method, edge samples) ->
    (mesh with gdf, membership, gsdf, info). A sample with fewer negative regions than ostia
    fails: its membership does not say where the branches leave."""
    sid, mesh, loops, method, edge_samples = job
    fields = gsdf_fields(mesh, loops, method, sid, edge_samples=edge_samples)
    info = fields["info"]
    if info["negative_regions"] != len(loops):
        raise SampleError(sid, STAGE, f"{info['negative_regions']} negative regions for "
                          f"{len(loops)} ostia", "check the ostium loops of stage branches")
    return with_gsdf(mesh, fields), info


def gsdf_datasets(done: dict, parameters: dict) -> dict:
    """``data``: the scaled parents with xi, eta, patch, gdf, membership, gsdf, and per sample
    the number of negative regions, of ostia and of membership/patch disagreements."""
    from ssm_lib.dataset import meshes_to_dataset, set_provenance

    data = meshes_to_dataset({s: m for s, (m, _) in done.items()})
    info = [i for _, i in done.values()]
    data["negative_regions"] = ("sample", np.array([i["negative_regions"] for i in info],
                                                   dtype=np.int64),
                                {"long_name": "connected regions with gsdf < 0"})
    data["ostia"] = ("sample", np.array([i["n_loops"] for i in info], dtype=np.int64),
                     {"long_name": "ostium loops"})
    data["disagreements"] = ("sample", np.array([
        -1 if i["disagreements"]["count"] is None else i["disagreements"]["count"]
        for i in info], dtype=np.int64),
        {"long_name": "vertices where membership and the patch flag disagree (-1: no patch)"})
    data.attrs["title"] = "geodesic signed distance to the ostia on the scaled parents (stage 05)"
    data.attrs["gsdf_method"] = parameters["method"]
    data.attrs["gsdf_convention"] = "gsdf = membership * gdf (mm): negative inside an ostium"
    set_provenance(data, "parameters", parameters)
    return {"data": data}
