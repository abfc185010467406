"""Whole-aorta surfaces: the parent surface on the common grid with each head vessel as a tube
along its centerline and radii, joined into one labelled, manifold triangle surface.

Three routes (:func:`whole_surface`; measured side by side in ``benchmarks/bench_whole.py``):
the **loft** (the default with the model's GSDF: each vessel lofted onto its ostium's GSDF zero
contour, :func:`lofted_surface`); the **hybrid** (``loft+boolean``: where two vessels share one
contour, the first lofted and the other united by manifold3d, :func:`_unite_leftovers`); and the
**boolean** route, the fallback where nothing can be lofted:

1. the parent: the grid surface (n_eta rings of n_xi points, periodic in xi), closed at both
   ends by a fan round each end ring's centroid;
2. each vessel: a tube of ``sides`` points per ring round its centerline (rings in
   rotation-minimising frames), started ``inset`` mm inside the parent along its first
   direction (so the union has no gap at the ostium) and run 1 mm past its end; closed by fans;
3. the union of the closed parent and the tubes by ``manifold3d`` (an exact, robust mesh
   boolean: its result is manifold by construction), each triangle keeping the input it came
   from (its label);
4. every end cut flat, by subtracting a box beyond its plane (no wider than the end needs, so
   a neighbouring vessel is not cut): the parent's inlet and outlet perpendicular to the
   parent's axis at its end rings (``end_margin`` mm inside their innermost points), each
   vessel's end perpendicular to its last centerline segment at its last point; the boxes'
   faces left on the surface (the caps) are removed, so the ends are open loops on their
   planes;
5. the blend: the vertices within ``blend`` mm of a seam (where a tube's triangles meet the
   parent's) are smoothed (Laplacian, weighted by nearness to the seam; boundary and far
   vertices fixed), which fills the crease of the union into a fillet about ``blend`` mm wide.

Labels per cell: 0 the parent wall, ``1 + j`` the j-th vessel of the call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: what a whole surface's ``label`` cell field means beyond 0 (the parent): 1 + vessel index
PARENT_LABEL = 0


@dataclass(frozen=True)
class Tube:
    """A head vessel to draw: its ``name``, centerline ``points`` (k, 3) from the ostium outward
    and ``radius`` (k,), mm."""

    name: str
    points: np.ndarray
    radius: np.ndarray


def _frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit tangents and two normals per point of a polyline, by parallel transport (the
    rotation-minimising frame: the rings do not twist)."""
    d = np.gradient(points, axis=0)
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.empty_like(t)
    u[0] = np.cross(t[0], a)
    u[0] /= np.linalg.norm(u[0])
    for i in range(1, len(t)):
        v = u[i - 1] - np.dot(u[i - 1], t[i]) * t[i]
        u[i] = v / np.linalg.norm(v)
    return t, u, np.cross(t, u)


def tube_surface(
    points: np.ndarray,
    radius: np.ndarray,
    sides: int = 32,
    start: float = 0.0,
    end: float = 0.0,
    taper: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube round a centerline (``points`` (k, 3), ``radius`` (k,)), extended ``start``
    mm before its first point (its radius going to ``taper`` times the first there) and ``end``
    mm past its last along their directions: (vertices (n, 3), triangles (m, 3)) oriented
    outward, fans closing both ends."""
    p = np.asarray(points, float)
    r = np.asarray(radius, float)
    t0 = p[1] - p[0]
    t0 /= np.linalg.norm(t0)
    t1 = p[-1] - p[-2]
    t1 /= np.linalg.norm(t1)
    if start > 0:
        q = np.linspace(start, 0.0, 6)[:-1]  # rings inside the parent, tapering inward
        p = np.vstack([p[0] - q[:, None] * t0, p])
        r = np.concatenate([r[0] * (1.0 - (1.0 - taper) * q / start), r])
    if end > 0:
        p, r = np.vstack([p, p[-1] + end * t1]), np.concatenate([r, [r[-1]]])
    t, u, w = _frames(p)
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(a)[None, :, None] * u[:, None] + np.sin(a)[None, :, None] * w[:, None]
    verts = (p[:, None] + r[:, None, None] * ring).reshape(-1, 3)
    n = len(p)
    tris = []
    for i in range(n - 1):
        for j in range(sides):
            a0, a1 = i * sides + j, i * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            tris += [[a0, a1, b1], [a0, b1, b0]]
    c0, c1 = len(verts), len(verts) + 1
    verts = np.vstack([verts, p[0], p[-1]])
    for j in range(sides):
        tris.append([c0, (j + 1) % sides, j])
        last = (n - 1) * sides
        tris.append([c1, last + j, last + (j + 1) % sides])
    return _outward(verts, np.asarray(tris, np.int64))


def _outward(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The triangles turned so the closed surface's signed volume is positive."""
    v = verts[tris]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
    return verts, (tris if vol > 0 else tris[:, ::-1].copy())


def closed_parent(
    points: np.ndarray, faces: np.ndarray, n_xi: int
) -> tuple[np.ndarray, np.ndarray]:
    """The parent's grid surface (``points`` (n_eta * n_xi, 3), eta-major) closed by a fan round
    each end ring's centroid, oriented outward."""
    p = np.asarray(points, float)
    n = len(p) // n_xi
    first, last = np.arange(n_xi), (n - 1) * n_xi + np.arange(n_xi)
    c0, c1 = len(p), len(p) + 1
    verts = np.vstack([p, p[first].mean(axis=0), p[last].mean(axis=0)])
    fans = [[c0, first[(j + 1) % n_xi], first[j]] for j in range(n_xi)]
    fans += [[c1, last[j], last[(j + 1) % n_xi]] for j in range(n_xi)]
    tris = np.vstack([np.asarray(faces, np.int64), np.asarray(fans, np.int64)])
    # the grid's own winding decides; the fans must agree with it: orient by edge pairing
    return _consistent(verts, tris, len(faces))


def split_parent(points: np.ndarray, faces: np.ndarray, gsdf: np.ndarray):
    """The parent's grid surface split along its GSDF zero contour (vertices exactly on it, by
    linear interpolation on the edges, as the contour itself is drawn): a PolyData with the
    point field ``gsdf`` (0 on the contour)."""
    import pyvista as pv

    mesh = pv.PolyData.from_regular_faces(np.asarray(points, float), np.asarray(faces, np.int64))
    mesh.point_data["gsdf"] = np.asarray(gsdf, float)
    if not (mesh["gsdf"] < 0).any():
        return mesh
    inside, outside = mesh.clip_scalar(scalars="gsdf", value=0.0, both=True)
    parts = [
        p.extract_surface(algorithm="dataset_surface").triangulate() for p in (inside, outside)
    ]
    out = parts[0].merge(parts[1], merge_points=True, tolerance=1e-9)
    out = out.extract_surface(algorithm="dataset_surface").triangulate().clean(tolerance=0.0)
    # VTK interpolates the clip scalar in single precision: the new points on the contour come
    # out within ~1e-7 mm of 0; they are on it
    g = np.asarray(out["gsdf"], float)
    g[np.abs(g) < 1e-6] = 0.0
    out.point_data["gsdf"] = g
    for name in ("vtkOriginalPointIds", "vtkOriginalCellIds"):
        out.point_data.pop(name, None)
        out.cell_data.pop(name, None)
    return out


def close_loops(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An open surface closed by a fan round each boundary loop's centroid, oriented outward."""
    import pyvista as pv

    from ssm_lib.geometry.mesh import boundary_loops

    loops = boundary_loops(pv.PolyData.from_regular_faces(verts, tris))
    out_v, fans = [np.asarray(verts, float)], []
    n = len(verts)
    for lp in loops:
        ids = np.asarray(lp.point_ids)
        c = n + len(out_v) - 1  # the centroids follow the surface's own vertices
        out_v.append(np.asarray(verts)[ids].mean(axis=0)[None])
        fans += [[c, ids[(j + 1) % len(ids)], ids[j]] for j in range(len(ids))]
    allv = np.vstack(out_v)
    tris = np.vstack([np.asarray(tris, np.int64), np.asarray(fans, np.int64).reshape(-1, 3)])
    return _consistent(allv, tris, len(tris) - len(fans))


def _consistent(verts, tris, n_wall) -> tuple[np.ndarray, np.ndarray]:
    """Turn the fans (the triangles after ``n_wall``) to the wall's winding (each interior edge
    is walked once each way), then the whole surface outward."""
    wall = {
        (int(a), int(b))
        for t in tris[:n_wall]
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    fixed = tris.copy()
    for i in range(n_wall, len(tris)):
        a, b, c = tris[i]
        if (int(a), int(b)) in wall or (int(b), int(c)) in wall or (int(c), int(a)) in wall:
            fixed[i] = tris[i][::-1]
    return _outward(verts, fixed)


def _manifold(verts: np.ndarray, tris: np.ndarray, face_id: np.ndarray | None = None):
    """A closed manifold3d Manifold of the triangles: one original (its own id through the
    booleans), or, with ``face_id``, its triangles carrying those ids instead."""
    import manifold3d as m3

    kw = {} if face_id is None else {"face_id": np.ascontiguousarray(face_id, np.uint64)}
    mesh = m3.Mesh64(
        vert_properties=np.ascontiguousarray(verts, np.float64),
        tri_verts=np.ascontiguousarray(tris, np.uint64),
        **kw,
    )
    out = m3.Manifold(mesh)
    if out.status() != m3.Error.NoError:
        raise ValueError(f"not a closed manifold: {out.status()}")
    return out.as_original() if face_id is None else out


@dataclass(frozen=True)
class EndPlane:
    """An open end: its plane (``origin``, unit ``normal`` pointing out of the surface) and
    which part it belongs to (``label``)."""

    origin: np.ndarray
    normal: np.ndarray
    label: int


def parent_end_planes(points: np.ndarray, n_xi: int, margin: float = 0.5) -> list[EndPlane]:
    """The parent's two end planes, perpendicular to the axis through the centroids of the end
    ring and the ring 3 in, placed ``margin`` mm inside the end ring's innermost point (a
    reconstructed end ring is not quite planar): every point of the ring lies beyond it."""
    p = np.asarray(points, float)
    n = len(p) // n_xi
    ring_pts = p.reshape(n, n_xi, 3)
    rings = ring_pts.mean(axis=1)
    out = []
    for end, inner in ((0, min(3, n - 1)), (n - 1, max(n - 4, 0))):
        nrm = rings[end] - rings[inner]
        nrm /= np.linalg.norm(nrm)
        h = (ring_pts[end] - rings[end]) @ nrm
        out.append(EndPlane(rings[end] + (h.min() - margin) * nrm, nrm, PARENT_LABEL))
    return out


def _cutter(plane: EndPlane, half_width: float, depth: float):
    """A box beyond ``plane``: its face on the plane, ``2 half_width`` across, ``depth`` deep."""
    import manifold3d as m3

    n = plane.normal
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    box = m3.Manifold.cube((2 * half_width, 2 * half_width, depth), center=True)
    frame = np.column_stack([u, w, n, plane.origin + 0.5 * depth * n])
    return box.transform(frame.tolist()).as_original()


def whole_surface(
    parent_points: np.ndarray,
    faces: np.ndarray,
    n_xi: int,
    tubes: Sequence[Tube],
    *,
    gsdf: np.ndarray | None = None,
    sides: int = 32,
    inset: float | None = None,
    end_margin: float = 0.5,
    blend: float = 3.0,
    blend_iterations: int = 20,
    taper: float = 0.5,
    route: str = "loft",
    fillet: float = 1.0,
):
    """One labelled surface of the parent (its grid ``parent_points`` eta-major with
    ``faces``) and the ``tubes`` (see the module docstring): a pyvista PolyData with cell field
    ``label`` (0 parent, 1 + j the j-th tube) and field data ``labels`` (the names), open at
    2 + len(tubes) flat ends. ``inset``: how far (mm) a tube starts inside the parent (default
    its first radius + 1 mm), its radius going down to ``taper`` times its first radius there
    (so that where it crosses the wall it stays within its ostium).

    With the parent's ``gsdf`` (per grid point; negative inside an ostium) the vessels join the
    parent along its GSDF zero contour, the model's ostia. ``route="loft"`` (the default):
    each vessel is lofted onto its ostium's contour (:func:`lofted_surface`); where that cannot
    be done (an ostium shared by two vessels, a contour not star-shaped from the vessel's axis)
    the whole surface takes the boolean route, ``route="boolean"``: the parent is split along the contour,
    the part of its wall inside an ostium that the tube leaves is smoothed into the fillet
    (``blend_iterations`` Laplacian steps with the contour held, plus ``blend`` mm of the tube
    next to the seam) and labelled with the nearest vessel, so each label's border with the
    parent is the contour. Without it the fillet is ``blend`` mm either side of the seam.
    ``fillet``: how far up each lofted vessel its fillet arrives, in its first radii."""
    import pyvista as pv

    if gsdf is not None and route == "loft" and len(tubes):
        surf, left = lofted_surface(
            parent_points, faces, n_xi, tubes, gsdf, end_margin=end_margin, fillet=fillet
        )
        if not left:
            surf.field_data["route"] = np.array(["loft"])
            return surf
        if len(left) < len(tubes):  # loft what can be, unite the rest with it
            try:
                return _unite_leftovers(
                    surf, tubes, left, sides, inset, taper, blend, blend_iterations
                )
            except ValueError:  # manifold3d refused the pieces: the boolean route below
                pass
    if gsdf is not None:
        split = split_parent(parent_points, faces, gsdf)
        pv_, pf = close_loops(np.asarray(split.points), split.regular_faces)
    else:
        split = None
        pv_, pf = closed_parent(parent_points, faces, n_xi)
    union = _manifold(pv_, pf)
    ids = {union.original_id(): PARENT_LABEL}
    for j, t in enumerate(tubes):
        pts, rad = np.asarray(t.points, float), np.asarray(t.radius, float)
        start = float(rad[0] + 1.0) if inset is None else float(inset)
        tv, tf = tube_surface(pts, rad, sides, start=start, end=1.0, taper=taper)
        tube = _manifold(tv, tf)
        ids[tube.original_id()] = 1 + j
        union = union + tube
    planes, widths = end_planes(parent_points, n_xi, tubes, end_margin)
    # each end cut flat by a box beyond its plane, no wider than the end needs (an infinite
    # plane would cut a neighbouring vessel too); the box's face there is the cap, removed
    caps = set()
    for pl, half in zip(planes, widths, strict=True):
        cut = _cutter(pl, half, 40.0)
        caps.add(cut.original_id())
        union = union - cut
    mesh = union.to_mesh64()
    verts = np.asarray(mesh.vert_properties)[:, :3].astype(float)
    tris = np.asarray(mesh.tri_verts).astype(np.int64)
    label = np.full(len(tris), -1, np.int64)
    run_index = np.asarray(mesh.run_index).astype(np.int64) // 3  # in triangle corners
    for r, oid in enumerate(np.asarray(mesh.run_original_id)):
        oid = int(oid)
        label[run_index[r] : run_index[r + 1]] = -2 if oid in caps else ids.get(oid, -1)
    keep = label != -2
    tris, label = tris[keep], label[keep]
    used = np.unique(tris)
    remap = np.full(len(verts), -1, np.int64)
    remap[used] = np.arange(len(used))
    verts, tris = verts[used], remap[tris]
    if split is not None and len(tubes):
        g = _parent_gsdf(verts, tris, label, split)
        label = _ostium_labels(verts, tris, label, g, tubes)
        verts = _fillet(verts, tris, label, g, blend, blend_iterations)
    elif blend > 0 and len(tubes):
        verts = _blend(verts, tris, label, blend, blend_iterations)
    out = pv.PolyData.from_regular_faces(verts, tris)
    out.cell_data["label"] = label
    out.field_data["labels"] = np.array(["parent", *[t.name for t in tubes]])
    out.field_data["route"] = np.array(["boolean"])
    return out


def _parent_gsdf(verts, tris, label, split) -> np.ndarray:
    """The GSDF of every vertex of the parent's triangles (barycentric on the split parent it
    lies on), +inf on the tubes' own vertices."""
    g = np.full(len(verts), np.inf)
    on = np.unique(tris[label == PARENT_LABEL].ravel())
    cell, closest = split.find_closest_cell(verts[on], return_closest_point=True)
    tri = split.regular_faces[cell]
    a, b, c = (np.asarray(split.points)[tri[:, k]] for k in range(3))
    v0, v1, v2 = b - a, c - a, np.asarray(closest) - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 0, d00 * d11 - d01 * d01, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    f = np.asarray(split["gsdf"])
    g[on] = (1 - w1 - w2) * f[tri[:, 0]] + w1 * f[tri[:, 1]] + w2 * f[tri[:, 2]]
    return g


def _ostium_labels(verts, tris, label, g, tubes) -> np.ndarray:
    """Parent triangles inside an ostium (every corner's GSDF <= 0) take the label of the
    nearest tube (by its first point)."""
    inside = (label == PARENT_LABEL) & (g[tris] <= 1e-9).all(axis=1)
    if not inside.any():
        return label
    c = verts[tris[inside]].mean(axis=1)
    starts = np.array([np.asarray(t.points[0], float) for t in tubes])
    nearest = np.argmin(np.linalg.norm(c[:, None] - starts[None], axis=-1), axis=1)
    out = label.copy()
    out[inside] = 1 + nearest
    return out


def _fillet(verts, tris, label, g, width: float, iterations: int) -> np.ndarray:
    """Laplacian smoothing with the parent outside the ostia held: free are the vertices inside
    an ostium (GSDF < 0) and the tubes' vertices within ``width`` mm of them (weighted down to
    0 at ``width``); boundary vertices stay."""
    from scipy import sparse
    from scipy.sparse import csgraph

    from ssm_lib.geometry.mesh import edge_face_counts

    n = len(verts)
    inside = np.isfinite(g) & (g < -1e-9)
    e = _edges(tris)
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    graph = sparse.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    weight = inside.astype(float)
    on_tube = np.zeros(n, bool)
    on_tube[tris[label != PARENT_LABEL].ravel()] = True
    on_tube &= ~np.isfinite(g)
    if inside.any() and width > 0:
        dist = csgraph.dijkstra(
            graph, directed=False, indices=np.flatnonzero(inside), min_only=True, limit=width
        )
        band = on_tube & np.isfinite(dist)
        weight[band] = np.maximum(weight[band], 1.0 - dist[band] / width)
    edges, counts = edge_face_counts(tris)
    weight[edges[counts == 1].ravel()] = 0.0
    movable = weight > 0
    if not movable.any():
        return verts
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    deg = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1)
    v = verts.copy()
    for _ in range(iterations):
        mean = adj @ v / deg[:, None]
        v[movable] += (0.5 * weight[:, None] * (mean - v))[movable]
    return v


def _edges(tris: np.ndarray) -> np.ndarray:
    e = np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _blend(verts, tris, label, width: float, iterations: int) -> np.ndarray:
    """Laplacian smoothing of the vertices within ``width`` mm (along the surface's edges) of a
    seam between the parent's triangles and a tube's, each moved in proportion to how near it
    is (1 on the seam, 0 at ``width``): the concave crease fills in to a fillet; boundary
    vertices stay."""
    from scipy import sparse
    from scipy.sparse import csgraph

    n = len(verts)
    parent = np.zeros(n, bool)
    vessel = np.zeros(n, bool)
    parent[tris[label == PARENT_LABEL].ravel()] = True
    vessel[tris[label != PARENT_LABEL].ravel()] = True
    seam = np.flatnonzero(parent & vessel)
    if not len(seam):
        return verts
    e = _edges(tris)
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    g = sparse.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    dist = csgraph.dijkstra(g, directed=False, indices=seam, min_only=True, limit=width)
    # boundary vertices (the open ends) stay where the cuts put them
    from ssm_lib.geometry.mesh import edge_face_counts

    edges, counts = edge_face_counts(tris)
    fixed = np.zeros(n, bool)
    fixed[edges[counts == 1].ravel()] = True
    weight = np.where(np.isfinite(dist) & ~fixed, 1.0 - np.clip(dist / width, 0, 1), 0.0)
    movable = weight > 0
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    deg = np.asarray(adj.sum(axis=1)).ravel()
    v = verts.copy()
    for _ in range(iterations):
        mean = adj @ v / np.maximum(deg, 1)[:, None]
        step = 0.5 * weight[:, None] * (mean - v)
        v[movable] += step[movable]
    return v


# --------------------------------------------------------------------------- fidelity
def cut_beyond(mesh, planes: Sequence[EndPlane], widths: Sequence[float], pieces: bool = False):
    """``mesh`` with what lies beyond each end plane removed, within ``widths[i]`` mm of the
    plane's origin across it (so the cut is local, as in :func:`whole_surface`); exact on the
    planes (a linear field clipped at 0).

    ``pieces=True`` (a vessel of an input mesh, which runs on past the model's end and may curve
    out of any local box): for each plane, every connected piece of the part beyond it (its
    far-side vertices, joined by edges) that crosses the plane within ``widths[i]`` mm of the
    origin goes (or, when none does, the one that crosses nearest it within twice that: the
    section of a fork is wider than its trunk), however far it runs; what lies beyond the plane
    elsewhere (a neighbouring vessel, the other limb of the arch) stays."""
    if not pieces:
        pts = np.asarray(mesh.points, float)
        f = np.full(len(pts), -np.inf)
        for pl, w in zip(planes, widths, strict=True):
            off = pts - pl.origin
            h = off @ pl.normal
            lateral = np.linalg.norm(off - h[:, None] * pl.normal, axis=1)
            f = np.maximum(f, np.minimum(h, w - lateral))
        return _clip_positive(mesh, f)
    out = mesh
    for pl, w in zip(planes, widths, strict=True):
        h = (np.asarray(out.points, float) - pl.origin) @ pl.normal
        drop = _pieces_through(out, h, pl, w)
        if drop.any():
            # the pieces to drop keep their distance (exact on the plane), the rest <= 0
            out = _clip_positive(out, np.where(drop, h, np.where(h > 0, -1.0, h)))
    return out


def _clip_positive(mesh, f: np.ndarray):
    """``mesh`` without where the point field ``f`` is positive (clipped exactly at f = 0)."""
    m = mesh.copy()
    m.point_data["_beyond"] = f
    out = m.clip_scalar(scalars="_beyond", value=0.0, invert=True)
    out = out.extract_surface(algorithm="dataset_surface").triangulate()
    out.point_data.pop("_beyond", None)
    return out


def _pieces_through(mesh, h: np.ndarray, plane: EndPlane, width: float) -> np.ndarray:
    """Per vertex: in a connected piece of the part beyond the plane (``h`` > 0, joined by
    edges) that crosses the plane within ``width`` mm of its origin."""
    from ssm_lib.geometry.mesh import pieces_beyond

    pts = np.asarray(mesh.points, float)
    beyond = h > 0
    if not beyond.any():
        return beyond
    region = pieces_beyond(mesh, h)
    tri = mesh.regular_faces
    e = np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    cross = beyond[e[:, 0]] != beyond[e[:, 1]]
    a, b = e[cross, 0], e[cross, 1]
    at = pts[a] + (h[a] / (h[a] - h[b]))[:, None] * (pts[b] - pts[a])  # where they cross it
    off = at - plane.origin
    lateral = np.linalg.norm(off - (off @ plane.normal)[:, None] * plane.normal, axis=1)
    far = np.where(beyond[a], a, b)
    pick = lateral < width
    if len(lateral) and not pick.any() and lateral.min() < 2 * width:
        # a vessel cut at its division: the section there is the fork's, wider than the
        # trunk and off its axis; its piece is the one that crosses nearest the origin
        pick = lateral == lateral.min()
    return np.isin(region, np.unique(region[far[pick]])) & beyond


def distances_to(points: np.ndarray, surface) -> np.ndarray:
    """Distance (mm) from each point to the nearest point of ``surface``'s triangles."""
    _, closest = surface.find_closest_cell(np.asarray(points, float), return_closest_point=True)
    return np.linalg.norm(np.asarray(closest) - points, axis=1)


def surface_distance(a, b) -> np.ndarray:
    """Symmetric surface distance samples (mm): every vertex of ``a`` to ``b`` and every vertex
    of ``b`` to ``a``, concatenated (mean, 95th percentile and maximum are taken over them)."""
    return np.concatenate(
        [distances_to(np.asarray(a.points), b), distances_to(np.asarray(b.points), a)]
    )


def end_planes(
    parent_points: np.ndarray, n_xi: int, tubes: Sequence[Tube], margin: float = 0.5
) -> tuple[list[EndPlane], list[float]]:
    """The end planes of the whole surface of these parts and the half widths of their cuts,
    as :func:`whole_surface` makes them (the parent's ends, then each tube's)."""
    planes = parent_end_planes(parent_points, n_xi, margin)
    ring = np.asarray(parent_points, float).reshape(-1, n_xi, 3)
    widths = [
        1.5 * np.linalg.norm(ring[k] - ring[k].mean(axis=0), axis=1).max() + 2.0 for k in (0, -1)
    ]
    for j, t in enumerate(tubes):
        d = t.points[-1] - t.points[-2]
        planes.append(EndPlane(np.asarray(t.points[-1], float), d / np.linalg.norm(d), 1 + j))
        widths.append(1.5 * float(t.radius[-1]) + 1.0)
    return planes, widths


# --------------------------------------------------------------------------- the loft route
def _hermite(a, ta, b, tb, t):
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    return h00 * a + h10 * ta + h01 * b + h11 * tb


def _loft(q: np.ndarray, wall_normal: np.ndarray, tube: Tube, fillet_rings: int, start: float):
    """The rings of a vessel lofted onto its ostium loop ``q`` (m, 3), in loop order: the fillet
    rings, then the tube's rings from ``start`` mm up its centerline to its end, each with m
    points at the loop points' angles round the tube's axis (so consecutive rings join by
    quads). None when the loop does not go once round the axis (not star-shaped from it)."""
    p = np.asarray(tube.points, float)
    r = np.asarray(tube.radius, float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    start = min(start, 0.5 * s[-1])
    keep = s > start
    p0 = np.array([np.interp(start, s, p[:, k]) for k in range(3)])
    pts = np.vstack([p0, p[keep]])
    rad = np.concatenate([[np.interp(start, s, r)], r[keep]])
    t, u, w = _frames(np.vstack([p[:1], pts]))
    t, u, w = t[1:], u[1:], w[1:]
    off = q - p[0]
    theta = np.unwrap(np.arctan2(off @ w[0], off @ u[0]))
    step = np.diff(np.append(theta, theta[0] + np.sign(theta[-1] - theta[0]) * 2 * np.pi))
    if (
        not (np.all(step > 0) or np.all(step < 0))
        or abs(abs(theta[-1] - theta[0] + step[-1]) - 2 * np.pi) > 1e-6
    ):
        return None
    ring = np.cos(theta)[None, :, None] * u[:, None] + np.sin(theta)[None, :, None] * w[:, None]
    tube_rings = pts[:, None] + rad[:, None, None] * ring  # (n_rings, m, 3)
    b = tube_rings[0]
    v = p[0] - q  # toward the axis
    ta = v - (v * wall_normal).sum(1)[:, None] * wall_normal
    ta /= np.maximum(np.linalg.norm(ta, axis=1), 1e-12)[:, None]
    length = np.linalg.norm(b - q, axis=1)[:, None]
    fillet = [
        _hermite(q, length * ta, b, length * t[0][None], k / (fillet_rings + 1))
        for k in range(1, fillet_rings + 1)
    ]
    return np.concatenate([np.asarray(fillet).reshape(-1, len(q), 3), tube_rings])


def _wall_normals(mesh, ids: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of ``mesh`` at ``ids`` (their sign does not matter here)."""
    f = mesh.regular_faces
    pts = np.asarray(mesh.points)
    fn = np.cross(pts[f[:, 1]] - pts[f[:, 0]], pts[f[:, 2]] - pts[f[:, 0]])
    n = np.zeros_like(pts)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n = n[ids]
    return n / np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]


def lofted_surface(
    parent_points: np.ndarray,
    faces: np.ndarray,
    n_xi: int,
    tubes: Sequence[Tube],
    gsdf: np.ndarray,
    *,
    fillet_rings: int = 6,
    start: float | None = None,
    end_margin: float = 0.5,
    relax: int = 30,
    fillet: float = 1.0,
):
    """One labelled surface of the parent and its vessels, each vessel lofted onto its ostium
    (the GSDF zero contour) instead of united with the parent (see :func:`whole_surface`):

    the parent, split along the contour, loses the wall inside its ostia and has its two ends cut
    flat; each ostium's loop is joined to the vessel whose first point is nearest it by
    ``fillet_rings`` rings of a cubic Hermite blend (leaving the wall along it, arriving along
    the vessel's axis ``start`` mm up the vessel, default ``fillet`` times its first radius),
    then the tube's
    rings, all with the loop's own points' angles round the axis, so the vessel meets the parent
    exactly at the contour; the fillet rings are then relaxed (``relax`` Laplacian steps, the
    contour and the tube held), which untangles a fillet whose blend curves cross where the
    contour is wavy. The vessel ends are flat (each last ring is perpendicular to the last
    segment); a contour no vessel comes through is closed as parent wall; the triangles face
    outward. Returns the PolyData (cell ``label`` 0 parent, 1 + j
    vessel j; field data ``labels``) and the tubes it could not loft (a loop shared by two
    vessels gives its second one; a loop not star-shaped from the vessel's axis), which
    :func:`whole_surface` unites by the boolean route."""
    import pyvista as pv

    from ssm_lib.geometry.mesh import boundary_loops

    split = split_parent(parent_points, faces, gsdf)
    outside = split.extract_cells(
        np.flatnonzero((np.asarray(split["gsdf"])[split.regular_faces] >= 0).all(axis=1))
    )
    outside = outside.extract_surface(algorithm="dataset_surface").triangulate().clean()
    planes, widths = end_planes(parent_points, n_xi, [], end_margin)  # the parent's two
    wall = cut_beyond(outside, planes, widths).clean()
    verts = [np.asarray(wall.points, float)]
    tris = [wall.regular_faces.astype(np.int64)]
    labels = [np.zeros(wall.n_cells, np.int64)]
    n = len(verts[0])
    loops = [lp for lp in boundary_loops(wall) if not _on_end(lp, planes)]
    starts = np.array([np.asarray(t.points[0], float) for t in tubes])
    taken: set[int] = set()
    free: list[np.ndarray] = []
    owner = {}
    for li, lp in enumerate(loops):
        d = np.linalg.norm(starts - lp.center, axis=1)
        j = int(np.argmin(d))
        if j in taken:
            continue
        owner[li] = j
        taken.add(j)
    left = [t for j, t in enumerate(tubes) if j not in taken]
    unlofted: set[int] = set()
    for li, j in owner.items():
        lp = loops[li]
        ids = np.asarray(lp.point_ids)
        q = np.asarray(wall.points)[ids]
        t = tubes[j]
        rings = _loft(
            q,
            _wall_normals(wall, ids),
            t,
            fillet_rings,
            fillet * float(t.radius[0]) if start is None else start,
        )
        if rings is None:
            left.append(t)
            unlofted.add(li)
            continue
        m = len(ids)
        new = rings.reshape(-1, 3)
        index = np.vstack([ids[None], n + np.arange(len(new)).reshape(-1, m)])
        a, b = index[:-1], index[1:]
        a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
        quads = np.concatenate([np.stack([a, a1, b1], -1), np.stack([a, b1, b], -1)], axis=1)
        quads = quads.reshape(-1, 3)
        verts.append(new)
        tris.append(quads)
        labels.append(np.full(len(quads), 1 + j, np.int64))
        free.append(n + np.arange(fillet_rings * m))  # the fillet rings, relaxed below
        n += len(new)
    # a contour no vessel is lofted onto (a small island of negative GSDF the model makes where
    # two ostia nearly touch, or one its vessel cannot be lofted onto, which the boolean route
    # then unites): closed as parent wall by a fan round its centroid, wound as the wall round it
    # (the wall's directed edges serve the vessels' winding too, in _agree)
    walked = {
        (int(a), int(b)) for t in tris[0] for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    for li, lp in enumerate(loops):
        if li in owner and li not in unlofted:
            continue
        ids = np.asarray(lp.point_ids)
        verts.append(np.asarray(wall.points)[ids].mean(axis=0)[None])
        nxt = np.roll(ids, -1)
        flip = (int(ids[0]), int(nxt[0])) in walked
        fan = (
            np.c_[nxt, ids, np.full(len(ids), n)] if flip else np.c_[ids, nxt, np.full(len(ids), n)]
        )
        tris.append(fan.astype(np.int64))
        labels.append(np.full(len(fan), PARENT_LABEL, np.int64))
        n += 1
    v = np.vstack(verts)
    f = _agree(np.vstack(tris), np.concatenate(labels), walked)
    if free and relax:
        v = _relax(v, f, np.concatenate(free), relax)
    # outward, as the boolean route's surface is: the winding that gives the surface closed at
    # its ends a positive volume (the grid's own winding may be either)
    f = close_loops(v, f)[1][: len(f)]
    out = pv.PolyData.from_regular_faces(v, f)
    out.cell_data["label"] = np.concatenate(labels)
    out.field_data["labels"] = np.array(["parent", *[t.name for t in tubes]])
    return out, left


def _on_end(loop, planes: Sequence[EndPlane], tol: float = 1e-5) -> bool:
    return any(abs(float((loop.center - pl.origin) @ pl.normal)) < tol for pl in planes)


def _agree(tris: np.ndarray, label: np.ndarray, walked: set) -> np.ndarray:
    """Each vessel's triangles turned to the parent wall's winding where they meet it (an edge
    of the ostium loop is walked once each way); ``walked``: the wall's directed edges."""
    wall = label == PARENT_LABEL
    out = tris.copy()
    for j in np.unique(label[~wall]):
        mine = np.flatnonzero(label == j)
        same = sum(
            (int(a), int(b)) in walked
            for t in tris[mine]
            for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
        )
        if same:
            out[mine] = tris[mine][:, ::-1]
    return out


def _relax(verts: np.ndarray, tris: np.ndarray, free: np.ndarray, iterations: int) -> np.ndarray:
    """Laplacian steps moving only the vertices ``free`` (the others held)."""
    from scipy import sparse

    n = len(verts)
    e = _edges(tris)
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()[free]
    deg = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1)
    v = verts.copy()
    for _ in range(iterations):
        v[free] += 0.5 * (adj @ v / deg[:, None] - v[free])
    return v


#: the face id of the caps that only close the pieces for the boolean (removed after it); a
#: wall's face id is 100 + its label
_FAN = 99


def _crossing(verts: np.ndarray, tris: np.ndarray) -> bool:
    """Whether two triangles that share no vertex cross."""
    from ssm_lib.geometry.intersect import self_intersections

    return len(self_intersections(verts, tris)) > 0


def _reach_in(rest, points: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A leftover vessel's centerline, made to start inside the closed surface ``rest`` (the
    parent with the lofted vessels): a vessel that shares an ostium leaves from the trunk it
    shares it with, but the model's vessel block moves independently of the parent's, so its
    first point can lie just outside the trunk (a tube that then misses the rest by 1-2 mm, a
    second piece). Then a point one first radius inside the nearest point of ``rest`` (along its
    inward normal) is put before the first point; a first point inside is left as it is."""
    import pyvista as pv

    first = pv.PolyData(np.asarray(points[:1], float))
    if first.compute_implicit_distance(rest)["implicit_distance"][0] <= 0:  # inside (or on)
        return points, radius
    cell, nearest = rest.find_closest_cell(points[0], return_closest_point=True)
    tri = rest.regular_faces[cell]
    p = np.asarray(rest.points)[tri]
    normal = np.cross(p[1] - p[0], p[2] - p[0])
    normal /= np.linalg.norm(normal)
    start = np.asarray(nearest, float) - float(radius[0]) * normal  # outward normal: step in
    return np.vstack([start, points]), np.concatenate([radius[:1], radius])


def _unite_leftovers(surf, tubes, left, sides, inset, taper, blend, iterations):
    """The hybrid route, for the vessels :func:`lofted_surface` could not loft (a vessel sharing
    an ostium with another runs inside it): the lofted surface, closed for the moment by fans
    over its open ends, united by manifold3d with each leftover tube, built to end exactly on
    its end plane (its last ring is perpendicular to its last segment) and closed there by a fan;
    the fans are then removed (so the ends stay open and flat, and no cutter touches a
    neighbour), and a ``blend`` mm fillet smooths where each united tube meets the rest."""
    import pyvista as pv

    verts, tris = np.asarray(surf.points, float), surf.regular_faces.astype(np.int64)
    label = np.asarray(surf.cell_data["label"], np.int64)
    cv, ct = close_loops(verts, tris)
    union = _manifold(cv, ct, np.concatenate([100 + label, np.full(len(ct) - len(tris), _FAN)]))
    index = {id(t): j for j, t in enumerate(tubes)}
    rest = pv.PolyData.from_regular_faces(cv, ct)
    for t in left:
        pts, rad = _reach_in(rest, np.asarray(t.points, float), np.asarray(t.radius, float))
        start = float(rad[0] + 1.0) if inset is None else float(inset)
        tv, tf = tube_surface(pts, rad, sides, start=start, end=0.0, taper=taper)
        code = np.full(len(tf), 100 + 1 + index[id(t)])
        # the fan on its end plane goes; the one at its start stays part of the tube: it is
        # inside the rest (and vanishes in the union) unless the tube starts outside it
        code[len(tf) - 2 * sides + 1 :: 2] = _FAN
        union = union + _manifold(tv, tf, code)
    mesh = union.to_mesh64()
    v = np.asarray(mesh.vert_properties)[:, :3].astype(float)
    f = np.asarray(mesh.tri_verts).astype(np.int64)
    code = np.asarray(mesh.face_id).astype(np.int64)
    keep = code >= 100
    f, lab = f[keep], code[keep] - 100
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    united = np.isin(lab, [1 + index[id(t)] for t in left])
    # the blend can fold the crease through the tube where it meets the rest at a grazing angle:
    # then it is made half as wide, and at last left out
    for width in (blend, blend / 2) if blend > 0 else ():
        smooth = _blend(v, f, np.where(united, 1, PARENT_LABEL), width, iterations)
        if not _crossing(smooth, f):
            v = smooth
            break
    out = pv.PolyData.from_regular_faces(v, f)
    out.cell_data["label"] = lab
    out.field_data["labels"] = np.array(["parent", *[t.name for t in tubes]])
    out.field_data["route"] = np.array(["loft+boolean"])
    return out
