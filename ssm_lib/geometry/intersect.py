"""Self-intersection of triangle surfaces: pairs of triangles that share no vertex and cross,
found with a sphere-tree broad phase (KD-trees of triangle centroids, per class of triangle size)
and an exact edge-triangle narrow phase. Used by the plausibility checks of generated shapes,
the whole-aorta surfaces and the CFD cases' checks."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["self_intersections"]


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def _segment_crosses(p: np.ndarray, q: np.ndarray, t: np.ndarray, eps: float = 1e-10) -> np.ndarray:
    """Whether segment p-q (n, 3) crosses the interior of triangle t (n, 3, 3)
    (Moller-Trumbore restricted to the segment, strict inequalities)."""
    d = q - p
    e1 = t[:, 1] - t[:, 0]
    e2 = t[:, 2] - t[:, 0]
    h = np.cross(d, e2)
    a = _dot(e1, h)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(a) > 1e-12 * scale
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
        s = p - t[:, 0]
        u = f * _dot(s, h)
        qv = np.cross(s, e1)
        v = f * _dot(d, qv)
        tt = f * _dot(e2, qv)
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (tt > eps) & (tt < 1 - eps)


def _near_pairs(c: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Pairs (i < j) of bounding spheres (centres ``c``, radii ``rad``) that may overlap:
    triangles are grouped by radius in classes a factor 2 apart, and each pair of classes is
    searched within the sum of their largest radii (one search at the largest radius would pair
    every small triangle with all those within it: millions of pairs for a surface with fine caps
    and coarse walls)."""
    r_min = max(float(rad.min()), 1e-12)
    cls = np.floor(np.log2(np.maximum(rad, r_min) / r_min)).astype(np.int64)
    groups = [np.flatnonzero(cls == k) for k in np.unique(cls)]
    trees = [cKDTree(c[g]) for g in groups]
    r_max = [float(rad[g].max()) for g in groups]
    out = []
    for a, (ga, ta) in enumerate(zip(groups, trees, strict=True)):
        p = ta.query_pairs(2.0 * r_max[a], output_type="ndarray")
        out.append(ga[p.reshape(-1, 2)])
        for b in range(a + 1, len(groups)):
            m = ta.sparse_distance_matrix(trees[b], r_max[a] + r_max[b], output_type="ndarray")
            out.append(np.column_stack([ga[m["i"]], groups[b][m["j"]]]))
    pairs = np.sort(np.concatenate(out).astype(np.int64), axis=1)
    return pairs[pairs[:, 0] != pairs[:, 1]]


def self_intersections(points: np.ndarray, faces: np.ndarray, chunk: int = 200_000) -> np.ndarray:
    """Pairs of triangles that share no vertex and intersect, int64 array (n_pairs, 2).

    Broad phase: a KD-tree of the triangle centroids (pairs closer than twice the largest
    bounding-sphere radius), then overlapping bounding boxes, then each triangle straddling the
    other's plane; narrow phase: each of the six edges of a pair against the other triangle.
    """
    points = np.asarray(points, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    tri = points[faces]
    c = tri.mean(axis=1)
    rad = np.linalg.norm(tri - c[:, None], axis=2).max(axis=1)
    pairs = _near_pairs(c, rad)
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)  # bounding boxes overlap
    pairs = pairs[near]
    i, j = pairs[:, 0], pairs[:, 1]
    share = (faces[i][:, :, None] == faces[j][:, None, :]).any(axis=(1, 2))
    pairs = pairs[~share]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    hits = []
    for k in range(0, len(pairs), chunk):
        pi, pj = pairs[k : k + chunk, 0], pairs[k : k + chunk, 1]
        a, b = tri[pi], tri[pj]
        # a triangle entirely on one side of the other's plane cannot touch it
        db = np.einsum("pvd,pd->pv", b - a[:, :1], normal[pi])
        da = np.einsum("pvd,pd->pv", a - b[:, :1], normal[pj])
        straddle = ~((db > 0).all(1) | (db < 0).all(1) | (da > 0).all(1) | (da < 0).all(1))
        pi, pj, a, b = pi[straddle], pj[straddle], a[straddle], b[straddle]
        hit = np.zeros(len(pi), dtype=bool)
        for s, e in ((0, 1), (1, 2), (2, 0)):
            hit |= _segment_crosses(a[:, s], a[:, e], b)
            hit |= _segment_crosses(b[:, s], b[:, e], a)
        hits.append(np.c_[pi, pj][hit])
    return np.concatenate(hits).astype(np.int64) if hits else np.zeros((0, 2), np.int64)
