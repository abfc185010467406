"""A whole-aorta surface made ready for simulation: its open ends named, optionally extended by
straight flow extensions, and closed by flat caps, with one face label per cell.

Face labels follow VMTK's ``CellEntityIds`` convention (``vmtkmeshgenerator``): the wall is 1,
the inlet 2, the outlets 3 and up. Here the inlet is the aortic root and the outlets are, in
this order, the descending aorta and the head vessels in their model slots (BCA, LCCA, LSA).

The open ends of a whole surface (:func:`ssm_lib.geometry.whole.whole_surface`) are cut flat,
perpendicular to their centerlines, so each end loop is planar (to about 1e-7 mm). A cap is the
Delaunay triangulation of the loop and of interior points on a lattice about one loop edge apart
(kept only when its own boundary is exactly the loop), else a fan from the centroid, which is
valid when the loop is star-shaped about it, as a vessel's cross-section is; a fan that would
fold refuses the case. A flow extension is the end loop swept straight along the end's outward
normal, ``length`` radii long, in rings about one loop edge apart; it belongs to the wall.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ssm_lib.geometry.mesh import boundary_loops, edge_face_counts

__all__ = ["WALL", "INLET", "Face", "CappedSurface", "cap_whole_surface"]

#: VMTK's CellEntityIds of the wall and the inlet; outlets are numbered from INLET + 1
WALL, INLET = 1, 2


@dataclass(frozen=True)
class Face:
    """One labelled face of a capped surface: its ``CellEntityIds`` value, name, kind ("wall",
    "inlet" or "outlet"), and for a cap its centre (mm), unit outward normal, area (mm2) and
    equivalent radius sqrt(area / pi) (mm)."""

    id: int
    name: str
    kind: str
    center: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    area: float = 0.0
    radius: float = 0.0

    def as_dict(self) -> dict:
        out = {"id": self.id, "name": self.name, "kind": self.kind}
        if self.kind != "wall":
            out |= {
                "center_mm": list(self.center),
                "normal": list(self.normal),
                "area_mm2": self.area,
                "equivalent_radius_mm": self.radius,
            }
        return out


@dataclass
class CappedSurface:
    """A closed surface (pyvista PolyData, cell array ``CellEntityIds``) and its faces, wall first."""

    mesh: object
    faces: list[Face]

    @property
    def caps(self) -> list[Face]:
        return [f for f in self.faces if f.kind != "wall"]


def _inside(poly: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Whether each 2D point of ``p`` lies inside the polygon ``poly`` (even-odd rule)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    x, y = p[:, :1], p[:, 1:]
    cross = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (cross & (x < xs)).sum(axis=1) % 2 == 1


def _cap(q: np.ndarray, normal: np.ndarray):
    """Triangles closing the planar loop ``q`` (n, 3), facing ``normal``: the loop and interior
    points on a hexagonal lattice about one loop edge apart, Delaunay-triangulated, the triangles
    inside the loop kept. Returns the interior points (k, 3) and the triangles (indices: the loop's
    n points, then the interior ones), or a fan from the centroid when the Delaunay triangles miss
    a loop edge; ``None`` triangles when even the fan would fold."""
    from scipy.spatial import Delaunay, cKDTree

    c = q.mean(axis=0)
    e1 = q[0] - c
    e1 -= (e1 @ normal) * normal
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = np.column_stack([(q - c) @ e1, (q - c) @ e2])
    n = len(q)
    h = float(np.mean(np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1)))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    ys = np.arange(lo[1], hi[1] + h, h * np.sqrt(3) / 2)
    grid = []
    for k, y in enumerate(ys):
        xs = np.arange(lo[0] + (k % 2) * h / 2, hi[0] + h, h)
        grid.append(np.column_stack([xs, np.full(len(xs), y)]))
    cand = np.concatenate(grid) if grid else np.zeros((0, 2))
    keep = _inside(uv, cand) & (cKDTree(uv).query(cand)[0] > 0.6 * h)
    inner = cand[keep]
    allp = np.concatenate([uv, inner])
    ring = np.arange(n)

    def ccw(t):
        a, b, d = allp[t[:, 0]], allp[t[:, 1]], allp[t[:, 2]]
        return (b[:, 0] - a[:, 0]) * (d[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (d[:, 0] - a[:, 0])

    tris = None
    if len(allp) >= 3:
        t = Delaunay(allp).simplices
        t = t[_inside(uv, allp[t].mean(axis=1))]
        t[ccw(t) < 0] = t[ccw(t) < 0][:, ::-1]
        # valid when the cap's own boundary is exactly the loop, each edge once, none shared
        # by more than two triangles (sliver triangles at nearly collinear loop points fail it)
        e, count = edge_face_counts(t)
        loop_edges = np.sort(np.column_stack([ring, np.roll(ring, -1)]), axis=1)
        if count.max(initial=0) <= 2 and np.array_equal(
            np.unique(e[count == 1], axis=0), np.unique(loop_edges, axis=0)
        ):
            tris = t
    if tris is None:  # the fan from the centroid: every triangle must turn the same way
        inner = np.zeros((1, 2))
        allp = np.concatenate([uv, inner])
        tris = np.column_stack([ring, np.roll(ring, -1), np.full(n, n)])
        turn = np.sign(ccw(tris))
        if (turn != turn[0]).any() or turn[0] == 0:
            return inner, None
        if turn[0] < 0:
            tris = tris[:, ::-1]
    return c + inner[:, :1] * e1 + inner[:, 1:] * e2, tris


def _extend(points, ring, normal, length, step):
    """Rings of a straight extension of the loop ``ring`` (point ids into ``points``) along
    ``normal``: the new points and, per ring, the ids of its points (the first is ``ring``)."""
    n = max(1, int(np.ceil(length / max(step, 1e-9))))
    base = points[ring]
    new = [base + (length * (s + 1) / n) * normal for s in range(n)]
    ids = [np.asarray(ring)] + [
        len(points) + s * len(ring) + np.arange(len(ring)) for s in range(n)
    ]
    return np.concatenate(new), ids


def _strip(a: np.ndarray, b: np.ndarray, forward: bool) -> np.ndarray:
    """Triangles joining two rings of equal length (``a`` the ring on the surface's side)."""
    a1, b1 = np.roll(a, -1), np.roll(b, -1)
    t = np.concatenate([np.column_stack([a, a1, b1]), np.column_stack([a, b1, b])])
    return t if forward else t[:, ::-1]


def cap_whole_surface(
    whole,
    vessel_names: Sequence[str],
    root_point: np.ndarray,
    *,
    extension: float = 0.0,
    label_field: str = "label",
) -> CappedSurface:
    """Name the open ends of a whole-aorta surface, extend them (optional) and cap them flat.

    Parameters
    ----------
    whole : pyvista.PolyData
        A whole-aorta surface with its open ends cut flat and a cell ``label``: 0 the parent
        wall, j the head vessel of slot j (1-based).
    vessel_names : sequence of str
        The slot names (label j is ``vessel_names[j - 1]``).
    root_point : array of shape (3,)
        A point at the aortic root (e.g. the centroid of the parent grid's first ring): of the
        parent's two open ends, the one nearest it is the inlet.
    extension : float
        Length of the straight flow extension at every end, in that end's radii (the mean
        distance of the end loop's points to its centre; 0: none).

    Returns
    -------
    CappedSurface
        The closed surface with ``CellEntityIds`` (wall 1, inlet 2, outlets 3 and up: the
        descending aorta, then the vessels in slot order) and the faces' names and geometry.

    Raises
    ------
    ValueError
        The ends are not one inlet, one descending aorta and one per vessel, or a cap would fold
        (a loop not star-shaped about its centroid).
    """
    points = np.asarray(whole.points, dtype=np.float64)
    tris = np.asarray(whole.regular_faces, dtype=np.int64)
    label = np.asarray(whole.cell_data[label_field])
    loops = boundary_loops(whole)
    # which part each loop closes: the label of the triangle along its first edge
    n_pts = len(points)
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    keys = directed[:, 0] * n_pts + directed[:, 1]
    edge_owner = dict(zip(keys.tolist(), np.tile(label, 3).tolist(), strict=True))
    edge_label = {}
    for loop in loops:
        a, b = int(loop.point_ids[0]), int(loop.point_ids[1])
        edge_label[(a, b)] = edge_owner.get(a * n_pts + b, edge_owner.get(b * n_pts + a))
    named: dict[str, object] = {}
    parent_loops = []
    for loop in loops:
        ids = loop.point_ids
        lab = edge_label[(int(ids[0]), int(ids[1]))]
        if lab == 0:
            parent_loops.append(loop)
        elif lab is not None and 1 <= lab <= len(vessel_names):
            name = vessel_names[lab - 1]
            if name in named:
                raise ValueError(f"the {name} has two open ends; expected one")
            named[name] = loop
    missing = [n for n in vessel_names if n not in named]
    if len(parent_loops) != 2 or missing:
        raise ValueError(
            f"the surface has {len(parent_loops)} parent ends (expected 2)"
            + (f" and no open end for {', '.join(missing)}" if missing else "")
        )
    root = np.asarray(root_point, dtype=np.float64)
    parent_loops.sort(key=lambda lp: float(np.linalg.norm(lp.center - root)))
    order = [("root", "inlet", parent_loops[0]), ("descending", "outlet", parent_loops[1])]
    order += [(n, "outlet", named[n]) for n in vessel_names]

    forward_keys = set(keys.tolist())
    all_points = [points]
    n_points = len(points)
    all_tris = [tris]
    ids = [np.full(len(tris), WALL, dtype=np.int32)]
    faces = [Face(WALL, "wall", "wall")]
    for k, (name, kind, loop) in enumerate(order):
        ring = np.asarray(loop.point_ids, dtype=np.int64)
        # the wall runs a -> b along the loop when the loop turns with the wall's edges
        forward = int(ring[0]) * n_pts + int(ring[1]) in forward_keys
        normal = np.asarray(loop.normal, dtype=np.float64)
        q = points[ring]
        if extension > 0:
            step = float(np.mean(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1)))
            cur = np.concatenate(all_points)
            new, rings = _extend(cur, ring, normal, extension * loop.radius, step)
            all_points.append(new)
            n_points += len(new)
            for a, b in zip(rings[:-1], rings[1:], strict=True):
                strip = _strip(a, b, not forward)
                all_tris.append(strip)
                ids.append(np.full(len(strip), WALL, dtype=np.int32))
            ring = rings[-1]
            q = np.concatenate(all_points)[ring]
        centre = q.mean(axis=0)
        inner, fan = _cap(q, normal)
        if fan is None:
            raise ValueError(
                f"the {name} cap would fold: its end loop is not star-shaped about its centroid"
            )
        local = np.concatenate([ring, n_points + np.arange(len(inner))])
        fan = local[fan]
        all_points.append(inner)
        n_points += len(inner)
        pts = np.concatenate(all_points)
        area = 0.5 * np.linalg.norm(
            np.cross(pts[fan[:, 1]] - pts[fan[:, 0]], pts[fan[:, 2]] - pts[fan[:, 0]]), axis=1
        )
        all_tris.append(fan)
        face_id = INLET + k
        ids.append(np.full(len(fan), face_id, dtype=np.int32))
        total = float(area.sum())
        faces.append(
            Face(
                face_id,
                name,
                kind,
                tuple(float(v) for v in centre),
                tuple(float(v) for v in normal),
                total,
                float(np.sqrt(total / np.pi)),
            )
        )
    import pyvista as pv

    mesh = pv.PolyData.from_regular_faces(np.concatenate(all_points), np.concatenate(all_tris))
    mesh.cell_data["CellEntityIds"] = np.concatenate(ids)
    return CappedSurface(mesh, faces)
