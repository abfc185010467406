"""Geodesic distance on a triangle surface from source vertices or from closed vertex loops:
:class:`GeodesicDistance` is built once per mesh and queried many times, with the one-call
:func:`geodesic_distance` beside it. Methods: ``"exact"`` (pygeodesic, Mitchell-Mount-Papadimitriou as implemented by
Kirsanov), ``"heat"`` (potpourri3d's heat method, fast and approximate) and ``"hybrid"`` (exact
up to ``band`` mm from the sources, where the sign and the zero level set are decided, with a
proof that no vertex in the band was missed; beyond it fast marching seeded with those exact
values, Richardson-extrapolated from the mesh and its midpoint subdivision). Only ``"exact"``
is exact everywhere; ``"hybrid"`` is exact in the band (bit-identical to ``"exact"`` there) and
approximate beyond it (on a 52k-vertex aorta: 0.04 mm median, 0.3 mm max error).

Units are mm. Heavy libraries (pygeodesic, potpourri3d) are imported where they are used.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = ["METHODS", "GeodesicDistance", "geodesic_distance"]


METHODS = ("exact", "heat", "hybrid")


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


def _split_loop_edges(
    points: np.ndarray, faces: np.ndarray, loops: Sequence[np.ndarray], k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def __init__(
        self,
        points,
        faces,
        method: str = "exact",
        *,
        band: float = 20.0,
        extrapolate: bool = True,
        t_coef: float = 1.0,
        use_robust: bool = False,
    ):
        pts = np.asarray(points, dtype=np.float64)
        tri = np.asarray(faces)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must have shape (n_points, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(
                f"points hold {int((~np.isfinite(pts)).any(axis=1).sum())} non-finite vertices"
            )
        if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0 or tri.dtype.kind not in "iu":
            raise ValueError(
                f"faces must be an int array of shape (n_faces, 3), got {tri.shape} {tri.dtype}"
            )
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
                raise ValueError(
                    f"{kind} could not be set up on this mesh: {exc} (it needs a "
                    "manifold triangle surface)"
                ) from None
        return self._cache[kind, key]

    # -- queries -----------------------------------------------------------------------------
    def _check_sources(self, sources) -> np.ndarray:
        src = np.unique(np.asarray(sources).ravel())
        if src.size == 0:
            raise ValueError("no source vertices")
        if src.dtype.kind not in "iu":
            raise ValueError(f"source vertices must be integers, got dtype {src.dtype}")
        if src.min() < 0 or src.max() >= self.n_points:
            raise ValueError(
                f"source vertex out of range [0, {self.n_points}): "
                f"{int(src.min())}..{int(src.max())}"
            )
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
            raise ValueError(
                "pygeodesic failed on this mesh (non-manifold or degenerate triangles?)"
            )
        return np.asarray(d, dtype=np.float64)

    def _exact(self, key, pts, tri, src, loops, edge_samples):
        skey, apts, atri, asrc = self._augmented(key, pts, tri, src, loops, edge_samples)
        return self._run_exact(skey, apts, atri, asrc, None, np.inf)[: len(pts)]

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
        graph = dijkstra(g, directed=False, indices=asrc, min_only=True)[: len(pts)]
        straight = cKDTree(apts[asrc]).query(pts)[0]
        e0 = _unique_edges(tri)
        h = float(np.linalg.norm(pts[e0[:, 0]] - pts[e0[:, 1]], axis=1).max())
        sure = float(graph[straight <= self.band + h].max())
        tries = [m for m in (1.2 * self.band + 2 * h,) if m < sure] + [sure]
        for m in tries:
            targets = np.flatnonzero(graph <= m)
            d = np.full(len(pts), np.inf)
            d[targets] = self._run_exact(
                skey, apts, atri, asrc, targets.astype(np.int32), m * (1 + 1e-9) + 1e-9
            )
            inside = np.isfinite(d)
            if inside.all():
                return d, np.inf
            mixed = tri[inside[tri].any(axis=1) & ~inside[tri].all(axis=1)]
            corners = mixed[inside[mixed]]
            bound = max(
                float(d[corners].min()) - h if len(corners) else -np.inf,
                float(straight[~inside].min()),
            )
            if bound >= self.band:
                break
        return d, bound

    def _heat(self, key, pts, tri, src):
        import potpourri3d as pp3d

        solver = self._solver(
            key,
            "the heat method",
            lambda: pp3d.MeshHeatMethodDistanceSolver(
                pts, tri, t_coef=self.t_coef, use_robust=self.use_robust
            ),
        )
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
        fmm = self._solver(
            key, "fast marching", lambda: pp3d.MeshFastMarchingDistanceSolver(pts, tri)
        )
        far = np.asarray(fmm.compute_distance(curves, vals, False), dtype=np.float64).ravel()
        if self.extrapolate:

            def build_fine():
                return pp3d.MeshFastMarchingDistanceSolver(*_subdivide(pts, tri))

            fine_solver = self._solver(key, "fast marching (subdivided)", build_fine)
            fine = np.asarray(
                fine_solver.compute_distance(curves, vals, False), dtype=np.float64
            ).ravel()[: len(pts)]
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
