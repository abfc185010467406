"""Plane sections of a surface: the closed curves where a plane cuts it, with their centroids and
sizes. :class:`SectionCutter` is built once per mesh and cut many times."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Section(NamedTuple):
    """A cross-section loop of a surface: equivalent radius sqrt(area / pi) (mm), centroid, and
    the largest distance of the loop from its centroid (mm): ``reach / radius`` is 1 for a
    circle and grows where the section runs into a branch."""

    radius: float
    centroid: np.ndarray
    reach: float


class SectionCutter:
    """Plane sections of one triangle surface, built once and queried many times (numpy).

    A query finds the triangle edges the plane crosses, joins the crossing points of each
    triangle into segments (oriented by the triangle's winding, so a closed section's shoelace
    area has one sign), and keeps the connected piece nearest the origin."""

    def __init__(self, mesh):
        from ssm_lib.geometry.mesh import faces_array

        self.points = np.asarray(mesh.points, float)
        f = faces_array(mesh)
        e = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        n = np.int64(len(self.points))
        keys, inv = np.unique(e[:, 0].astype(np.int64) * n + e[:, 1], return_inverse=True)
        self.edges = np.column_stack([keys // n, keys % n])
        inv = inv.ravel()
        self.face_edges = inv.reshape(3, -1).T  # (n_faces, 3) edge ids
        self.faces = f
        # the (one or two) triangles of each edge: -1 where there is none
        self.edge_faces = np.full((len(self.edges), 2), -1)
        face_of = np.tile(np.arange(len(f)), 3)
        order = np.argsort(inv, kind="stable")
        first = np.ones(len(inv), bool)
        first[1:] = inv[order][1:] != inv[order][:-1]
        self.edge_faces[inv[order][first], 0] = face_of[order][first]
        self.edge_faces[inv[order][~first], 1] = face_of[order][~first]

    def __call__(self, origin, normal) -> Section:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        origin = np.asarray(origin, float)
        normal = np.asarray(normal, float)
        none = Section(0.0, origin, 0.0)
        d = (self.points - origin) @ normal
        d[d == 0.0] = 1e-12  # a vertex on the plane counts on one side (one crossing point)
        side = d > 0
        a, b = self.edges[:, 0], self.edges[:, 1]
        crossing = side[a] != side[b]
        if crossing.sum() < 3:
            return none
        ce = np.flatnonzero(crossing)
        fe = self.face_edges
        mark = np.zeros(len(self.faces), bool)
        ef = self.edge_faces[ce].ravel()
        mark[ef[ef >= 0]] = True
        faces = np.flatnonzero(mark)
        hit = crossing[fe[faces]]
        faces = faces[hit.sum(axis=1) == 2]
        if len(faces) < 3:
            return none
        t = d[a[ce]] / (d[a[ce]] - d[b[ce]])
        cp = self.points[a[ce]] + t[:, None] * (self.points[b[ce]] - self.points[a[ce]])
        node = np.full(len(self.edges), -1)
        node[ce] = np.arange(len(ce))
        two = crossing[fe[faces]]
        pick = np.argsort(~two, axis=1, kind="stable")[:, :2]
        s0 = node[fe[faces, pick[:, 0]]]
        s1 = node[fe[faces, pick[:, 1]]]
        # Orient each segment by its triangle's winding (a consistent direction around a loop).
        tri = self.points[self.faces[faces]]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("ij,ij->i", cp[s1] - cp[s0], np.cross(normal, fn)) < 0
        s0, s1 = np.where(flip, s1, s0), np.where(flip, s0, s1)
        g = coo_matrix((np.ones(len(s0)), (s0, s1)), shape=(len(ce), len(ce)))
        _, label = connected_components(g, directed=False)
        keep = label == label[np.argmin(np.linalg.norm(cp - origin, axis=1))]
        seg = keep[s0]
        if seg.sum() < 3:
            return none
        s0, s1 = s0[seg], s1[seg]
        u = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(normal, u)
        q = cp - origin
        x, y = q @ u, q @ v
        cross = x[s0] * y[s1] - x[s1] * y[s0]
        area = 0.5 * np.sum(cross)
        if abs(area) < 1e-9:
            return none
        cx = np.sum((x[s0] + x[s1]) * cross) / (6 * area)
        cy = np.sum((y[s0] + y[s1]) * cross) / (6 * area)
        centroid = origin + cx * u + cy * v
        return Section(
            float(np.sqrt(abs(area) / np.pi)),
            centroid,
            float(np.linalg.norm(cp[keep] - centroid, axis=1).max()),
        )


def cross_section(mesh, origin, normal) -> Section:
    """The surface's cross-section loop around ``origin`` in the plane (``origin``, ``normal``);
    radius 0 if there is none. For many sections of one mesh, build a :class:`SectionCutter`."""
    return SectionCutter(mesh)(origin, normal)
