"""Remeshing onto the common (xi, eta) grid: each grid node located in the parent's own triangles.

Stage 07. Every sample's parent carries a bijective map to the (xi, eta) rectangle
``[-pi, pi) x [0, 1]`` (periodic in xi, seam at +-pi). A grid node is located in the triangle of
that map that contains it (triangles that straddle the seam are unwrapped and kept twice, shifted
by +-2 pi, so the seam is periodic), and x, y, z and the point fields are interpolated with the
node's barycentric weights in that triangle. The remeshed points therefore lie *on* the parent's
triangles (distance ~1e-13 mm), unlike a Delaunay interpolation over the scattered (xi, eta)
points (``scipy.interpolate.griddata``), which bridges the seam and holes and leaves the nodes at
xi = -pi outside its convex hull.

Point location is vectorised: the triangles are binned by their bounding boxes in a uniform bucket
grid over the (xi, eta) plane (bucket size about the median triangle size, so each triangle lands
in a few buckets), and each node is tested only against the triangles of its bucket: 0.1 s for
the 100 x 100 grid on a 50k-vertex parent, no empty node (``benchmarks/bench_remesh.py``; griddata:
0.5 s or more and 1 % of the nodes empty at xi = -pi, 0.06 mm off the surface).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from ssm_lib.errors import SampleError
from ssm_lib.geometry.mesh import faces_array

__all__ = [
    "DEFAULT_FIELDS",
    "Grid",
    "RemeshResult",
    "grid",
    "locate",
    "remesh",
    "surface_distance",
]

DEFAULT_FIELDS = ("x", "y", "z", "gsdf")
_TWO_PI = 2.0 * np.pi
_XYZ = {"x": 0, "y": 1, "z": 2}


class Grid(NamedTuple):
    """The common (xi, eta) grid and its triangulation.

    Vertex order is **eta-major**: vertex ``j * n_xi + k`` is at ``xi = -pi + 2 pi k / n_xi``
    (``k < n_xi``) and ``eta = j / (n_eta - 1)``. So each ring of constant eta is a contiguous
    block of ``n_xi`` vertices with xi increasing (``ring j = vertices[j*n_xi:(j+1)*n_xi]``);
    ring 0 is the inlet (eta = 0), ring ``n_eta - 1`` the outlet (eta = 1).

    ``faces`` (int64, shape (2 n_xi (n_eta - 1), 3)) triangulates the grid periodically in xi
    (the last column connects to the first): each quad ``a = (k, j)``, ``b = (k+1, j)``,
    ``c = (k, j+1)``, ``d = (k+1, j+1)`` gives triangles ``(a, b, d)`` and ``(a, d, c)``, both
    counter-clockwise in the (xi, eta) plane (xi to the right, eta up). Whether their 3-D normals
    point out of the vessel depends on the handedness of the parameterization (the thesis's xi
    increases clockwise seen from the root).
    """

    xi: np.ndarray
    eta: np.ndarray
    faces: np.ndarray
    n_xi: int
    n_eta: int

    def ring(self, j: int) -> slice:
        """Vertex indices of ring ``j`` (eta = j / (n_eta - 1)) as a slice."""
        return slice(j * self.n_xi, (j + 1) * self.n_xi)


class RemeshResult(NamedTuple):
    """One sample on the grid.

    ``values``: ndarray of shape (n_grid, n_fields), the interpolated fields in ``fields`` order
    (x, y, z in mm, gsdf in mm). ``triangle``: int64 (n_grid,), index of the parent triangle each
    node lies in (into the parent's faces). ``weights``: (n_grid, 3) barycentric weights of the
    node in that triangle (non-negative, summing to 1), for the triangle's corners in face order.
    ``max_distance``: largest distance (mm) of a remeshed point to the parent surface, from an
    independent closest-point query (NaN when not computed).
    """

    values: np.ndarray
    fields: tuple[str, ...]
    triangle: np.ndarray
    weights: np.ndarray
    max_distance: float


def grid(n_xi: int = 100, n_eta: int = 100) -> Grid:
    """The common grid: ``n_xi`` nodes around (xi in [-pi, pi)) by ``n_eta`` rings (eta in [0, 1],
    both ends included), eta-major; see :class:`Grid` for the vertex order and the faces."""
    n_xi, n_eta = int(n_xi), int(n_eta)
    if n_xi < 3 or n_eta < 2:
        raise ValueError(f"the grid needs n_xi >= 3 and n_eta >= 2, got n_xi={n_xi}, n_eta={n_eta}")
    k = np.arange(n_xi)
    j = np.arange(n_eta)
    xi = np.tile(-np.pi + _TWO_PI * k / n_xi, n_eta)
    eta = np.repeat(j / (n_eta - 1), n_xi)
    jj, kk = np.meshgrid(j[:-1], k, indexing="ij")
    a = (jj * n_xi + kk).ravel()
    b = (jj * n_xi + (kk + 1) % n_xi).ravel()
    c, d = a + n_xi, b + n_xi
    faces = np.stack([np.c_[a, b, d], np.c_[a, d, c]], axis=1).reshape(-1, 3)
    return Grid(xi, eta, faces.astype(np.int64), n_xi, n_eta)


# --------------------------------------------------------------------------- point location
def _seam_triangles(
    xi: np.ndarray, eta: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle (xi, eta) corners with the seam made periodic.

    A triangle whose corners' xi spread over more than pi straddles the seam: its corners with
    the smaller xi are moved by +2 pi, and the triangle is kept twice, at that position and
    shifted by -2 pi, so that both sides of the seam are covered.

    Returns ``corners`` of shape (n, 3, 2) and ``owner`` (n,), the face index of each.
    """
    cx = xi[faces]
    ce = eta[faces]
    spread = cx.max(axis=1) - cx.min(axis=1)
    seam = spread > np.pi
    sx = cx[seam]
    sx = np.where(sx < sx.max(axis=1, keepdims=True) - np.pi, sx + _TWO_PI, sx)
    owner = np.concatenate([np.arange(len(faces)), np.flatnonzero(seam), np.flatnonzero(seam)])
    cx_all = np.concatenate([np.where(seam[:, None], np.nan, cx), sx, sx - _TWO_PI])
    ce_all = np.concatenate([ce, ce[seam], ce[seam]])
    keep = ~np.isnan(cx_all[:, 0])
    return np.stack([cx_all[keep], ce_all[keep]], axis=-1), owner[keep]


def _barycentric(corners: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric weights (n, 3) of points p (n, 2) in triangles corners (n, 3, 2); rows of a
    degenerate triangle are -inf."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    lam = np.stack([1.0 - l1 - l2, l1, l2], axis=1)
    lam[~np.isfinite(lam).all(axis=1) | (den == 0)] = -np.inf
    return lam


def locate(
    xi: np.ndarray, eta: np.ndarray, faces: np.ndarray, query: np.ndarray, tol: float = 1e-9
) -> tuple[np.ndarray, np.ndarray]:
    """Find the triangle of a periodic (xi, eta) map that contains each query point.

    Parameters
    ----------
    xi, eta : ndarray of shape (n_points,)
        The map's vertex coordinates; xi in [-pi, pi) (periodic), eta in [0, 1].
    faces : int ndarray of shape (n_faces, 3)
    query : ndarray of shape (n_query, 2)
        (xi, eta) of the points to locate, xi in [-pi, pi].
    tol : float
        A point counts as inside a triangle when its smallest barycentric weight is >= -tol
        (points on edges, such as grid nodes on the eta = 0 and 1 boundary loops, have weights
        of 0 up to rounding). Among the triangles that contain a point, the one in which it is
        deepest (largest smallest weight) is used.

    Returns
    -------
    triangle : int64 ndarray of shape (n_query,)
        Face index, -1 where the point lies in no triangle.
    weights : ndarray of shape (n_query, 3)
        Barycentric weights for the face's corners, clipped to >= 0 and renormalised (so the
        interpolated point lies on the triangle); NaN where not found.
    """
    xi = np.asarray(xi, dtype=np.float64)
    eta = np.asarray(eta, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    query = np.asarray(query, dtype=np.float64).reshape(-1, 2)
    n_q = len(query)
    triangle = np.full(n_q, -1, dtype=np.int64)
    weights = np.full((n_q, 3), np.nan)
    if len(faces) == 0 or n_q == 0:
        return triangle, weights
    corners, owner = _seam_triangles(xi, eta, faces)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    pad = (hi - lo) * max(tol, 0.0) * 4 + 1e-12
    lo, hi = lo - pad, hi + pad

    # Buckets about the median triangle size: each triangle falls into ~1-4 buckets.
    origin = np.minimum(lo.min(axis=0), query.min(axis=0))
    extent = np.maximum(hi.max(axis=0), query.max(axis=0)) - origin
    size = np.median(hi - lo, axis=0)
    size = np.maximum(size, extent / 4096.0)
    nb = np.maximum(np.ceil(extent / size).astype(np.int64), 1)
    i0 = np.clip(np.floor((lo - origin) / size).astype(np.int64), 0, nb - 1)
    i1 = np.clip(np.floor((hi - origin) / size).astype(np.int64), 0, nb - 1)
    span = i1 - i0 + 1
    count = span[:, 0] * span[:, 1]
    tri = np.repeat(np.arange(len(corners)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    bx = i0[tri, 0] + local % span[tri, 0]
    by = i0[tri, 1] + local // span[tri, 0]
    bucket = by * nb[0] + bx
    order = np.argsort(bucket, kind="stable")
    tri_sorted = tri[order]
    start = np.searchsorted(bucket[order], np.arange(nb[0] * nb[1] + 1))

    qb = np.clip(np.floor((query - origin) / size).astype(np.int64), 0, nb - 1)
    qbucket = qb[:, 1] * nb[0] + qb[:, 0]
    n_cand = start[qbucket + 1] - start[qbucket]
    q_rep = np.repeat(np.arange(n_q), n_cand)
    off = np.arange(n_cand.sum()) - np.repeat(np.cumsum(n_cand) - n_cand, n_cand)
    cand = tri_sorted[start[qbucket][q_rep] + off]
    lam = _barycentric(corners[cand], query[q_rep])
    score = lam.min(axis=1)

    has = np.flatnonzero(n_cand > 0)
    if len(has) == 0:
        return triangle, weights
    seg = (np.cumsum(n_cand) - n_cand)[has]
    best = np.maximum.reduceat(score, seg)
    is_best = score == np.repeat(best, n_cand[has])
    first = np.flatnonzero(is_best)
    qf, idx = np.unique(q_rep[first], return_index=True)
    pick = first[idx]
    found = best[np.searchsorted(has, qf)] >= -tol
    qf, pick = qf[found], pick[found]
    w = np.clip(lam[pick], 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    triangle[qf] = owner[cand[pick]]
    weights[qf] = w
    return triangle, weights


# --------------------------------------------------------------------------- remeshing
def _field(mesh, name: str, sample: str) -> np.ndarray:
    if name in _XYZ:
        return np.asarray(mesh.points, dtype=np.float64)[:, _XYZ[name]]
    if name not in mesh.point_data:
        raise SampleError(
            sample,
            f"the parent mesh has no point field {name!r} "
            f"(it has {sorted(mesh.point_data.keys())})",
            "stage 06 (gsdf) gives xi, eta and gsdf on every vertex; remesh the "
            "output of that stage or pass fields= that exist",
        )
    arr = np.asarray(mesh.point_data[name])
    if arr.ndim != 1:
        raise SampleError(
            sample, f"point field {name!r} has shape {arr.shape}; only scalar fields are remeshed"
        )
    return arr.astype(np.float64)


def surface_distance(mesh, points: np.ndarray) -> np.ndarray:
    """Distance (mm) of each point (n, 3) to the nearest point of the triangle surface ``mesh``
    (an independent closest-point query with VTK's cell locator)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    _, closest = mesh.find_closest_cell(points, return_closest_point=True)
    return np.linalg.norm(points - np.asarray(closest).reshape(-1, 3), axis=1)


def remesh(
    mesh,
    n_xi: int = 100,
    n_eta: int = 100,
    fields: Sequence[str] = DEFAULT_FIELDS,
    sample: str = "",
    *,
    tol: float = 1e-9,
    check_distance: bool = True,
) -> RemeshResult:
    """Interpolate a parameterized parent onto the common (xi, eta) grid.

    Parameters
    ----------
    mesh : pyvista.PolyData
        The parent (triangles, mm) with point fields ``xi`` in [-pi, pi) and ``eta`` in [0, 1]
        (exactly 0 on the inlet loop and 1 on the outlet loop) forming a bijective map, and the
        fields to interpolate.
    n_xi, n_eta : int
        Grid size (see :func:`grid`).
    fields : sequence of str
        What to interpolate: ``"x"``, ``"y"``, ``"z"`` (the vertex coordinates) and point field
        names. Default x, y, z, gsdf.
    sample : str
        Sample id, for error messages.
    tol : float
        Barycentric tolerance of the point location (see :func:`locate`).
    check_distance : bool
        Measure ``max_distance``, the remeshed points' largest distance (mm) to the parent surface,
        with an independent closest-point query (about 0.1 s for 10k nodes); NaN when False.

    Returns
    -------
    RemeshResult
        ``values`` ndarray of shape (n_xi * n_eta, len(fields)) in the grid's eta-major vertex
        order, plus the triangle and barycentric weights of each node and ``max_distance``.

    Raises
    ------
    SampleError
        If xi/eta or a field is missing or not finite, or if a grid node lies in no triangle
        (a hole or fold in the parameterization, or eta not reaching 0 or 1).
    """
    fields = tuple(str(f) for f in fields)
    if not mesh.is_all_triangles or mesh.n_cells == 0:
        raise SampleError(
            sample,
            "the parent is not a triangle surface",
            "triangulate it (mesh.triangulate()) before remeshing",
        )
    faces = faces_array(mesh)
    xi = _field(mesh, "xi", sample)
    eta = _field(mesh, "eta", sample)
    if not (np.isfinite(xi).all() and np.isfinite(eta).all()):
        raise SampleError(
            sample, "xi or eta is not finite on some vertices", "check stage 02 (parameterize)"
        )
    if xi.min() < -np.pi - 1e-9 or xi.max() > np.pi + 1e-9:
        raise SampleError(
            sample,
            f"xi spans [{xi.min():.4g}, {xi.max():.4g}], outside [-pi, pi)",
            "xi is an angle in radians wrapped to [-pi, pi)",
        )
    values_src = np.stack([_field(mesh, f, sample) for f in fields], axis=1)
    if not np.isfinite(values_src).all():
        bad = [f for f, ok in zip(fields, np.isfinite(values_src).all(axis=0)) if not ok]
        raise SampleError(
            sample,
            f"fields {bad} are not finite on some vertices",
            "check the stage that made them",
        )

    g = grid(n_xi, n_eta)
    triangle, weights = locate(xi, eta, faces, np.c_[g.xi, g.eta], tol=tol)
    missing = np.flatnonzero(triangle < 0)
    if len(missing):
        mx, me = g.xi[missing], g.eta[missing]
        ends = int(np.sum((me == 0) | (me == 1)))
        seam = int(np.sum((me > 0) & (me < 1) & (np.abs(mx) >= np.pi - _TWO_PI / g.n_xi)))
        first = ", ".join(f"({a:.4f}, {b:.4f})" for a, b in zip(mx[:3], me[:3]))
        raise SampleError(
            sample,
            f"{len(missing)} of {len(g.xi)} grid nodes lie in no triangle of the (xi, eta) map "
            f"({ends} on the end rings, {seam} at the seam, {len(missing) - ends - seam} "
            f"elsewhere; first (xi, eta): {first}; eta spans [{eta.min():.4g}, "
            f"{eta.max():.4g}])",
            "the map must cover [-pi, pi) x [0, 1] without holes or folds, with eta exactly 0 "
            "and 1 on the end loops: check stages 02 (parameterize) and 05 (gsdf)",
        )
    corner = faces[triangle]
    values = np.einsum("nc,ncf->nf", weights, values_src[corner])
    max_distance = float("nan")
    if check_distance:
        pts = np.einsum("nc,ncd->nd", weights, np.asarray(mesh.points, np.float64)[corner])
        max_distance = float(surface_distance(mesh, pts).max())
    return RemeshResult(values, fields, triangle, weights, max_distance)


# ------------------------------------------------------------------------- ostium landmarks
def ostium_landmarks(mesh, sample: str = "") -> tuple[float, float, float]:
    """(xi centre, lowest eta, highest eta) of the ostia of a parent with a ``membership`` field:
    the circular mean xi and the eta range of the vertices inside or on an ostium."""
    mem = np.asarray(mesh.point_data["membership"]) if "membership" in mesh.point_data else None
    if mem is None or not np.any(mem <= 0):
        raise SampleError(
            sample,
            "no ostium to take landmarks from",
            "run the gsdf stage first, or set remesh.landmarks none",
        )
    inside = mem <= 0
    xi, eta = np.asarray(mesh["xi"])[inside], np.asarray(mesh["eta"])[inside]
    return float(np.angle(np.mean(np.exp(1j * xi)))), float(eta.min()), float(eta.max())


def warp_to_landmarks(mesh, own: tuple[float, float, float], target: tuple[float, float, float]):
    """A copy of ``mesh`` whose (xi, eta) are moved so its ostium landmarks land on ``target``:
    xi turned by the difference of the xi centres, eta mapped piecewise linearly through
    (0, 0), (lo, target lo), (hi, target hi), (1, 1). Both maps are monotone, so a bijective
    (xi, eta) map stays bijective; the ends stay at eta 0 and 1."""
    out = mesh.copy()
    xi = np.asarray(mesh["xi"]) + (target[0] - own[0])
    out.point_data["xi"] = np.mod(xi + np.pi, 2 * np.pi) - np.pi
    out.point_data["eta"] = np.interp(
        np.asarray(mesh["eta"]), [0.0, own[1], own[2], 1.0], [0.0, target[1], target[2], 1.0]
    )
    return out


def cohort_landmarks(
    landmarks: Mapping[str, tuple[float, float, float]],
) -> tuple[float, float, float]:
    """The cohort's mean landmarks (circular mean for xi)."""
    v = np.array(list(landmarks.values()), float)
    return (
        float(np.angle(np.mean(np.exp(1j * v[:, 0])))),
        float(v[:, 1].mean()),
        float(v[:, 2].mean()),
    )
