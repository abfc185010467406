"""Checks of a CFD case that would fail, each independent of the mesher's word: every function
returns the problems found as sentences (an empty list when there are none).

- the capped surface: no open edge, no edge of more than two triangles, one orientation
  (each directed edge once), no two triangles crossing (the triangle-triangle test of
  :func:`ssm_lib.shape.generate.self_intersections`), a positive enclosed volume, every face label
  present as exactly one connected piece, every cap planar;
- the volume mesh: every tetrahedron of positive volume, its boundary (the tetrahedron faces used
  once) exactly the labelled boundary triangles, every label present, and its volume that of the
  surface within a tolerance (the remeshed wall cuts chords across the curved one);
- the boundary conditions: the outlet flows sum to the inlet flow.
"""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.mesh import edge_face_counts

__all__ = ["surface_problems", "volume_problems", "flow_problems", "PLANAR_TOL_MM"]

#: how far (mm) a cap's points may lie from its best-fit plane
PLANAR_TOL_MM = 1e-3


def volume_tolerance(edge_size: float, radius: float) -> float:
    """The relative volume a mesh at ``edge_size`` may lose against the surface of a vessel of
    ``radius``: a circle of radius r drawn with chords of length h keeps a fraction
    sin(2 pi / n) n / (2 pi) ~ 1 - (h / r)^2 / 6 of its area (n = 2 pi r / h); twice that, plus
    1 %."""
    return 0.01 + (float(edge_size) / float(radius)) ** 2 / 3.0


def _pieces(tris: np.ndarray) -> int:
    """Connected pieces of a set of triangles (sharing edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(tris) == 0:
        return 0
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    owner = np.tile(np.arange(len(tris)), 3)
    e.sort(axis=1)
    key = e[:, 0] * (int(e.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    a, b = owner[order][:-1][same], owner[order][1:][same]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(tris), len(tris)))
    return int(connected_components(g, directed=False)[0])


def enclosed_volume(points: np.ndarray, tris: np.ndarray) -> float:
    """Signed volume (mm3) enclosed by a closed triangle surface (positive when outward)."""
    p = np.asarray(points, dtype=np.float64)[np.asarray(tris)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def surface_problems(points, tris, ids, expected_ids) -> list[str]:
    """Problems of a capped surface (``ids``: its CellEntityIds; ``expected_ids``: wall first,
    then the caps, which must be planar)."""
    from ssm_lib.geometry.intersect import self_intersections

    points = np.asarray(points, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    ids = np.asarray(ids)
    out = []
    _, counts = edge_face_counts(tris)
    if (counts == 1).any():
        out.append(f"{int((counts == 1).sum())} open edges after capping")
    if (counts > 2).any():
        out.append(f"{int((counts > 2).sum())} edges with more than two triangles (not manifold)")
    d = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    if len(np.unique(d, axis=0)) != len(d):
        out.append("inconsistent orientation: a directed edge is used twice")
    crossing = len(self_intersections(points, tris))
    if crossing:
        out.append(f"{crossing} pairs of triangles cross (self-intersection)")
    vol = enclosed_volume(points, tris)
    if vol <= 0:
        out.append(f"the surface encloses a volume of {vol:.3g} mm3 (inward or not closed)")
    present = set(np.unique(ids).tolist())
    expected = list(expected_ids)
    if present != set(expected):
        out.append(f"face labels {sorted(present)}, expected {sorted(expected)}")
    for fid in expected:
        sel = tris[ids == fid]
        n = _pieces(sel)
        if sel.size and n != 1:
            out.append(f"face {fid} is {n} pieces, not one")
        if fid != expected[0] and sel.size:
            q = points[np.unique(sel)]
            c = q - q.mean(axis=0)
            off = np.abs(c @ np.linalg.svd(c, full_matrices=False)[2][2]).max()
            if off > PLANAR_TOL_MM:
                out.append(f"cap {fid} is not planar: a point lies {off:.3g} mm off its plane")
    return out


def _unique_triples(f: np.ndarray, return_counts: bool = False):
    """``np.unique(np.sort(f, axis=1), axis=0)``, ten times faster: each sorted triple is one
    int64 key (lexicographic order is the keys' order) while the point ids allow it."""
    f = np.sort(np.asarray(f, dtype=np.int64), axis=1)
    n = int(f.max(initial=0)) + 1
    if n**3 >= 2**63:
        return np.unique(f, axis=0, return_counts=return_counts)
    key = (f[:, 0] * n + f[:, 1]) * n + f[:, 2]
    u, c = np.unique(key, return_counts=True)
    out = np.column_stack([u // (n * n), (u // n) % n, u % n])
    return (out, c) if return_counts else out


def _free_faces(tets: np.ndarray, prisms: np.ndarray | None = None):
    """The element faces used by one element only, as sorted vertex triples (triangles) and
    sorted quadruples (the prisms' quadrilaterals). ``prisms`` are in VTK's wedge order."""
    tri = [tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]]
    quad = np.zeros((0, 4), np.int64)
    if prisms is not None and len(prisms):
        tri += [prisms[:, [0, 1, 2]], prisms[:, [3, 4, 5]]]
        quad = np.concatenate(
            [prisms[:, [0, 1, 4, 3]], prisms[:, [1, 2, 5, 4]], prisms[:, [2, 0, 3, 5]]]
        )
    u, c = _unique_triples(np.concatenate(tri), return_counts=True)
    q, qc = np.unique(np.sort(quad, axis=1), axis=0, return_counts=True)
    return u[c == 1], q[qc == 1]


def volume_problems(
    mesh, expected_ids, surface_volume: float, tolerance: float = 0.02, planes=None, flat=None
) -> list[str]:
    """Problems of a volume mesh (:class:`ssm_lib.cfd.volume.VolumeMesh`) against the face
    labels it must carry and the volume of the surface it fills (within ``tolerance``, relative:
    :func:`volume_tolerance`): every element positive, its free faces exactly the labelled
    boundary, each label present. ``planes`` ({label: (centre, normal)}) are the caps' planes:
    each cap face of the mesh must lie within ``flat`` mm of its plane (default
    :data:`PLANAR_TOL_MM`, as the capped surface's caps)."""
    from ssm_lib.cfd.volume import prism_volumes, signed_volumes

    out = []
    if len(mesh.tets) == 0:
        return ["no tetrahedra"]
    vol = signed_volumes(mesh.points, mesh.tets)
    if (vol <= 0).any():
        out.append(
            f"{int((vol <= 0).sum())} tetrahedra with non-positive volume (min {vol.min():.3g} mm3)"
        )
    total = float(vol.sum())
    if len(mesh.prisms):
        worst, pvol = prism_volumes(mesh.points, mesh.prisms)
        if (worst <= 0).any():
            out.append(
                f"{int((worst <= 0).sum())} boundary-layer prisms with an inverted part "
                f"(min {worst.min():.3g} mm3)"
            )
        total += float(pvol.sum())
    free, free_quads = _free_faces(mesh.tets, mesh.prisms)
    bnd = _unique_triples(mesh.boundary)
    if len(bnd) != len(mesh.boundary):
        out.append("a boundary triangle is listed twice")
    if len(free) != len(bnd) or not np.array_equal(free, bnd):
        out.append(
            f"the elements' boundary ({len(free)} triangles) is not the labelled boundary "
            f"({len(bnd)} triangles)"
        )
    quads = np.unique(np.sort(mesh.quads, axis=1), axis=0)
    if len(quads) != len(free_quads) or not np.array_equal(quads, free_quads):
        out.append(
            f"the prisms' boundary ({len(free_quads)} quadrilaterals) is not the labelled "
            f"boundary ({len(quads)} quadrilaterals)"
        )
    present = set(np.unique(np.concatenate([mesh.boundary_ids, mesh.quad_ids])).tolist())
    if present != set(expected_ids):
        out.append(f"boundary labels {sorted(present)}, expected {sorted(expected_ids)}")
    for label, (centre, normal) in (planes or {}).items():
        ids = np.unique(
            np.concatenate(
                [
                    mesh.boundary[mesh.boundary_ids == label].ravel(),
                    mesh.quads[mesh.quad_ids == label].ravel(),
                ]
            )
        )
        off = np.abs((mesh.points[ids] - np.asarray(centre)) @ np.asarray(normal))
        if len(off) and off.max() > (PLANAR_TOL_MM if flat is None else flat):
            out.append(f"face {label} of the mesh is {off.max():.2f} mm off its cap's plane")
    if abs(total - surface_volume) > tolerance * abs(surface_volume):
        out.append(
            f"the mesh's volume {total:.1f} mm3 differs from the surface's "
            f"{surface_volume:.1f} mm3 by more than {tolerance:.1%}"
        )
    return out


def flow_problems(bc: dict, rtol: float = 1e-9) -> list[str]:
    """The outlet flows of ``case.json``'s boundary conditions must sum to the inlet flow."""
    q = bc["inlet"]["flow"]
    s = sum(o["murray_flow"] for o in bc["outlets"])
    if abs(s - q) > rtol * abs(q):
        return [f"the outlet flows sum to {s:.6g} m3/s, not the inlet's {q:.6g} m3/s"]
    return []
