"""Volume meshes of capped, labelled surfaces with gmsh (tetrahedra, and boundary-layer prisms
along the wall), and their quality measured from the elements themselves.

Why gmsh (measured on the synthetic model's mean whole aorta, 161 cm3, one core; see
``benchmarks/bench_cases.py`` and README):

- it remeshes the surface to the target edge size, so the tetrahedra are isotropic up to the wall;
  TetGen keeps the input triangles (the parent grid's are about 1 x 3.7 mm) or splits them
  itself, and at 1 mm made 2.1-3.3 million tetrahedra in 100-155 s against gmsh's 0.83 million;
- its HXT algorithm is the fastest 3D mesher we measured here;
- it makes boundary-layer prisms (``extrudeBoundaryLayer``), which TetGen does not.

The route: the capped surface goes in as one discrete surface; :func:`gmsh.model.mesh.
classifySurfaces` splits it into patches that can be parametrised (the caps meet the wall at
90 degrees, so they are patches of their own) and ``createGeometry`` parametrises them. That fails
for some feature angles on some shapes ("wrong topology of boundary mesh for parametrization"),
so the angles of :data:`FEATURE_ANGLES` are tried in turn. Each patch takes the face label of the
input triangles it covers (it must cover one label only). Then gmsh meshes the surface at the
target size (2D Delaunay, half the time of gmsh's default frontal algorithm here) and the volume
inside it. When a 3D algorithm fails, the next is tried, then a finer size (:data:`ROUND_EDGES`);
a surface that no angle parametrises is refused at once, since no size or algorithm changes that.

Boundary layers (``layers`` > 0): the wall alone goes in, is parametrised and remeshed as above,
and its mesh is extruded inward into prism layers (the first a tenth of the edge size thick by
default, each next 1.2 times thicker) along its vertex normals, smoothed over a few rings
(:func:`smooth_normals`, given to gmsh as a vector view) so that they turn gradually at the
wall's creases; a plane surface closes the core at each end and gmsh meshes the core with
tetrahedra. The layers' end faces are put back in the caps' planes, and the prisms are checked
both before and after that move (it can invert a prism at a cap's rim). Where prisms invert (where
a remeshed triangle cuts across a bend tighter than the edge size, it can lie 60-80 degrees off the
surface it remeshes), gmsh's own normals are tried, then no layers; ``case.json`` records what was
tried and why (:data:`LAYER_TRIES`).

The second try rounds the wall's creases first (:func:`soften_creases`: where two wall triangles
meet at more than 45 degrees, 10 Taubin passes over the wall's vertices within two edge sizes).
Measured on the demo's first case (gmsh 4.15.2, one thread, on a shared, loaded machine): its
40 inverted prisms sit in one cluster at the brachiocephalic artery's junction with the arch,
where the input wall folds at up to 115 degrees between triangles, some degenerate. There gmsh's
remeshed wall itself folds (17 pairs of neighbouring remeshed triangles more than 90 degrees
apart, up to 180), and normals cannot mend that: vertex normals of the remeshed wall (0-5
smoothing passes), turned towards each adjacent triangle they made more than 73 degrees with,
still left 11 vertices with one (up to 139 degrees off), and 37-46 prisms predicted inverted.
Refining by curvature (``Mesh.MeshSizeFromCurvature`` 12) made 3.5 times the tetrahedra in
155 s and 66 inverted prisms; smoothing the normals over a 1.5 mm ball of the
input instead of 5 rings left 29. With the creases rounded the first case meshes with no
inverted prism (points moved up to 1.2 mm, the enclosed volume by -0.008 %), at about the
cost of one try. The rounding is a second try, not the first, because the demo's second case,
which meshes with layers at once, gets worse when rounded (radius-edge ratio p99 1.244 ->
1.339, 1.6 % more tetrahedra); rounding along the normals only (no tangential drift) refolds
the wall and gmsh can no longer parametrise it.

Meshing the volume inside the input triangles as they are (no parametrisation) was measured as
a fallback and dropped: on the synthetic draws gmsh refused, it either failed too (HXT: "no
tetrahedra") or took 730 s with a 1st-percentile dihedral angle of 4.7 degrees; TetGen on the
same surfaces made 3.1 million tetrahedra in 142 s, some degenerate, or stopped with an internal
error.

Quality is computed here from the elements, not taken from the mesher: signed volumes (each
prism as three tetrahedra), and for the tetrahedra the dihedral angles and the radius-edge ratio
(circumradius over shortest edge; 0.61 for the regular tetrahedron).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from contextlib import contextmanager

import numpy as np

__all__ = [
    "FEATURE_ANGLES",
    "VolumeMesh",
    "layer_heights",
    "prism_volumes",
    "signed_volumes",
    "soften_creases",
    "tet_quality",
    "tetrahedralize",
]

#: the feature angles (degrees) tried in turn to split the capped surface into patches
FEATURE_ANGLES = (60.0, 75.0, 45.0, 30.0, 20.0)
#: when the target size fails, the size is cut to give this many edges round the thinnest end
ROUND_EDGES = 12


def _sizes(edge_size: float, min_radius: float | None) -> list[float]:
    """The edge sizes to try in turn: the target, then one that puts :data:`ROUND_EDGES` edges
    round the thinnest end (a coarse wall can cut through a thin vessel, which the 3D mesher then
    refuses)."""
    sizes = [float(edge_size)]
    if min_radius:
        fine = 2 * np.pi * float(min_radius) / ROUND_EDGES
        if fine < 0.95 * edge_size:
            sizes.append(fine)
    return sizes


#: smoothing passes over the wall's vertex normals, along which the layers are extruded
NORMAL_SMOOTHING = 5
#: the boundary layers tried in turn while some of their prisms invert (at a crease of the
#: wall, or where a remeshed triangle cuts across a tight bend), before the volume is meshed
#: without them: (first layer height as a fraction of the asked one, smoothing passes of the
#: extrusion normals, None for gmsh's own, whether the wall's creases are rounded first by
#: :func:`soften_creases`)
LAYER_TRIES = ((1.0, NORMAL_SMOOTHING, False), (1.0, NORMAL_SMOOTHING, True), (1.0, None, False))
#: before the layered tries, the wall's creases sharper than this (degrees between two wall
#: triangles) are rounded over this many edge sizes round them, with this many smoothing passes
#: (:func:`soften_creases`)
CREASE_ANGLE, CREASE_RADIUS, CREASE_PASSES = 45.0, 2.0, 10
#: gmsh's 3D algorithms, by number
ALGORITHMS = {10: "HXT", 1: "Delaunay"}


@contextmanager
def _session(gmsh, threads: int, optimize: bool, curvature: int):
    """A gmsh session with this module's options, finalised on the way out."""
    # no SIGINT handler: this runs on dask worker threads
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.option.setNumber("General.NumThreads", int(threads))
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", int(curvature))
        gmsh.option.setNumber("Mesh.Optimize", int(bool(optimize)))
        gmsh.option.setNumber("Mesh.Algorithm", 5)  # 2D Delaunay: half the time of the default
        yield
    finally:
        gmsh.finalize()


@contextmanager
def _quiet_output():
    """Silence what gmsh's C++ code prints on the process's stdout and stderr (HXT prints its
    errors there whatever General.Terminal says); its errors still come back as exceptions."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


class VolumeMesh:
    """A volume mesh: ``points`` (n, 3) mm, ``tets`` (m, 4) positively oriented (VTK's order),
    ``prisms`` (k, 6) of the boundary layers in VTK's wedge order (positive), and the labelled
    boundary: triangles ``boundary`` (b, 3) with their face labels ``boundary_ids``, and the
    quadrilaterals ``quads`` (q, 4) where a boundary layer meets a cap, with ``quad_ids``."""

    def __init__(
        self, points, tets, boundary, boundary_ids, prisms=None, quads=None, quad_ids=None
    ):
        self.points = np.asarray(points, dtype=np.float64)
        self.tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
        self.prisms = np.zeros((0, 6), np.int64) if prisms is None else np.asarray(prisms, np.int64)
        self.boundary = np.asarray(boundary, dtype=np.int64)
        self.boundary_ids = np.asarray(boundary_ids, dtype=np.int32)
        self.quads = np.zeros((0, 4), np.int64) if quads is None else np.asarray(quads, np.int64)
        self.quad_ids = (
            np.zeros(0, np.int32) if quad_ids is None else np.asarray(quad_ids, np.int32)
        )
        self.mesher = "gmsh"
        self.edge_size = float("nan")  # the edge size the mesh was made at
        self.layers: tuple[float, ...] = ()  # the boundary layers' cumulative heights (mm)
        self.notes: list[str] = []  # the attempts that failed before this mesh was made
        # the wall meshed with its creases rounded (soften_creases): the points moved and the
        # largest move (mm), 0 when the wall is meshed as given
        self.wall_rounded: tuple[int, float] = (0, 0.0)

    def renumbered(self) -> VolumeMesh:
        """The same mesh with its points in reverse Cuthill-McKee order (:func:`locality_order`)
        and each kind of cell sorted by its lowest point: the points of a cell, and the cells
        that share points, sit close together in the arrays. A solver's matrix then has a
        narrow band (the demo's case: the largest index gap within a tetrahedron goes from
        144,586 to 2,359), and ``mesh.vtu``'s connectivity compresses to about 0.6 of its size."""
        order = locality_order(len(self.points), [self.tets, self.prisms])
        new = np.empty(len(order), dtype=np.int64)
        new[order] = np.arange(len(order))

        def sort(cells, *values):
            cells = new[cells]
            by = np.argsort(cells.min(axis=1), kind="stable") if len(cells) else slice(None)
            return (cells[by], *(v[by] for v in values))

        (tets,) = sort(self.tets)
        (prisms,) = sort(self.prisms)
        boundary, boundary_ids = sort(self.boundary, self.boundary_ids)
        quads, quad_ids = sort(self.quads, self.quad_ids)
        out = VolumeMesh(self.points[order], tets, boundary, boundary_ids, prisms, quads, quad_ids)
        out.mesher, out.edge_size, out.layers, out.notes, out.wall_rounded = (
            self.mesher, self.edge_size, self.layers, list(self.notes), self.wall_rounded,
        )  # fmt: skip
        return out

    def to_grid(self):
        """A pyvista UnstructuredGrid holding the tetrahedra and prisms (``CellEntityIds`` 0)
        and the boundary triangles and quadrilaterals (their face labels), as VMTK's mesh
        generator writes them."""
        import pyvista as pv

        blocks = [
            (self.tets, pv.CellType.TETRA, np.zeros(len(self.tets), np.int32)),
            (self.prisms, pv.CellType.WEDGE, np.zeros(len(self.prisms), np.int32)),
            (self.boundary, pv.CellType.TRIANGLE, self.boundary_ids),
            (self.quads, pv.CellType.QUAD, self.quad_ids),
        ]
        blocks = [b for b in blocks if len(b[0])]
        cells = np.concatenate(
            [np.column_stack([np.full(len(c), c.shape[1]), c]).ravel() for c, _, _ in blocks]
        )
        types = np.concatenate([np.full(len(c), t, dtype=np.uint8) for c, t, _ in blocks])
        grid = pv.UnstructuredGrid(cells, types, self.points)
        grid.cell_data["CellEntityIds"] = np.concatenate([ids for _, _, ids in blocks])
        return grid


def locality_order(n_points: int, cells: Sequence[np.ndarray]) -> np.ndarray:
    """A numbering of ``n_points`` points that keeps each cell's points close: the reverse
    Cuthill-McKee order (scipy) of the graph joining every two points of a cell, over the
    blocks of ``cells`` (each (m, k) point indices). Returns ``order``: new point i is old
    point ``order[i]``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    blocks = [np.asarray(b, dtype=np.int32) for b in cells if np.size(b)]
    pairs = [np.triu_indices(b.shape[1], k=1) for b in blocks]  # each two points of a cell once
    n = sum(len(b) * len(i) for b, (i, _) in zip(blocks, pairs))
    if not n:
        return np.arange(n_points)
    rows, cols = np.empty(2 * n, np.int32), np.empty(2 * n, np.int32)  # both ways: symmetric
    at = 0
    for b, (i, j) in zip(blocks, pairs):
        m = len(b) * len(i)
        rows[at : at + m], cols[at : at + m] = b[:, i].ravel(), b[:, j].ravel()
        rows[n + at : n + at + m], cols[n + at : n + at + m] = cols[at : at + m], rows[at : at + m]
        at += m
    graph = coo_matrix((np.ones(2 * n, bool), (rows, cols)), shape=(n_points, n_points)).tocsr()
    del rows, cols
    return reverse_cuthill_mckee(graph, symmetric_mode=True).astype(np.int64)


#: VTK's wedge order from gmsh's prism order, and back (the permutation is its own inverse):
#: gmsh's first triangle turns towards the second, VTK's away from it
PRISM_GMSH_VTK = [0, 2, 1, 3, 5, 4]
#: a prism in gmsh's order as three tetrahedra, each positive when the prism is
_PRISM_TETS = [(0, 1, 2, 3), (1, 2, 3, 4), (2, 3, 4, 5)]


def prism_volumes(points: np.ndarray, prisms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed volume (mm3) of each prism in VTK's wedge order: the smallest of its three
    tetrahedra's, times three (negative when any part of it is inverted), and its volume when
    all three are positive. Returns (smallest_part_times_3, volume)."""
    g = np.asarray(prisms, dtype=np.int64)[:, PRISM_GMSH_VTK]
    parts = np.stack([signed_volumes(points, g[:, list(t)]) for t in _PRISM_TETS], axis=1)
    return 3.0 * parts.min(axis=1), parts.sum(axis=1)


#: a prism's vertex order of the other handedness (VTK's order either way)
_MIRROR = [0, 2, 1, 3, 5, 4]


def _positive_prism_parts(points, prisms) -> np.ndarray:
    """:func:`prism_volumes`' smallest part (times 3) of each prism, in whichever of the two
    handednesses makes most of them positive."""
    if np.median(prism_volumes(points, prisms)[1]) < 0:
        prisms = prisms[:, _MIRROR]
    return prism_volumes(points, prisms)[0]


def smooth_normals(points: np.ndarray, tris: np.ndarray, passes: int) -> np.ndarray:
    """Unit vertex normals of a triangle surface (area-weighted, as the triangles face), each
    then replaced ``passes`` times by the normalised mean of its own and its neighbours'. At a
    crease of the wall the extrusion directions then turn over a few rings of vertices
    instead of one, so the offset layers do not fold there."""
    from scipy.sparse import coo_matrix

    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tris, dtype=np.int64)
    face = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])  # twice the area, outward
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, t[:, k], face)
    rows = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    cols = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(p), len(p))).tocsr()
    adj.data[:] = 1.0  # each neighbour once, however many triangles it shares
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    for _ in range(int(passes)):
        n = n + adj @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n


def soften_creases(
    points: np.ndarray,
    tris: np.ndarray,
    labels: np.ndarray,
    wall: int,
    angle: float,
    radius: float,
    passes: int,
) -> tuple[np.ndarray, int]:
    """The surface's points with its wall's creases rounded: where two wall triangles meet at
    more than ``angle`` degrees, the wall's vertices within ``radius`` mm of the crease are
    smoothed ``passes`` times (Taubin's pair of steps, 0.5 then -0.53 of the mean of the
    vertex's neighbours over the wall, which barely shrinks the surface); the caps, and the
    wall's vertices on them, stay where they are. Returns the points and how many moved."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import cKDTree

    p = np.array(points, dtype=np.float64)
    t = np.asarray(tris, dtype=np.int64)
    labels = np.asarray(labels)
    face = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(t)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    pair = (edges[:-1] == edges[1:]).all(axis=1)  # an edge of two triangles, listed twice
    a, b = owner[:-1][pair], owner[1:][pair]
    cos = np.einsum("ij,ij->i", face[a], face[b])
    sharp = (cos < np.cos(np.radians(angle))) & (labels[a] == wall) & (labels[b] == wall)
    if not sharp.any():
        return p, 0
    on_cap = np.zeros(len(p), dtype=bool)
    on_cap[t[labels != wall].ravel()] = True
    on_wall = np.zeros(len(p), dtype=bool)
    on_wall[t[labels == wall].ravel()] = True
    near, _ = cKDTree(p[np.unique(edges[:-1][pair][sharp])]).query(p, distance_upper_bound=radius)
    move = on_wall & ~on_cap & np.isfinite(near)
    w = t[labels == wall]
    rows = np.concatenate([w[:, 0], w[:, 1], w[:, 2], w[:, 1], w[:, 2], w[:, 0]])
    cols = np.concatenate([w[:, 1], w[:, 2], w[:, 0], w[:, 0], w[:, 1], w[:, 2]])
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(p), len(p))).tocsr()
    adj.data[:] = 1.0  # each neighbour once
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)[:, None]
    for _ in range(int(passes)):
        for step in (0.5, -0.53):
            p[move] += step * (adj @ p / degree - p)[move]
    return p, int(move.sum())


def layer_heights(layers: int, first: float, growth: float) -> list[float]:
    """The cumulative heights (mm) of ``layers`` boundary layers, the first ``first`` mm thick,
    each next one ``growth`` times the one before."""
    return [float(first * sum(growth**i for i in range(k + 1))) for k in range(int(layers))]


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume (mm3) of each tetrahedron; positive in VTK's vertex order."""
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets)]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", np.cross(a, b), c) / 6.0


def tet_quality(points: np.ndarray, tets: np.ndarray) -> dict:
    """Quality of tetrahedra from their vertices: element count, signed volume (min, total),
    dihedral angles (min, max, the 1st percentile of each element's minimum; degrees) and the
    radius-edge ratio (circumradius over shortest edge: max, 99th percentile, mean)."""
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets)]
    vol = signed_volumes(points, tets)
    # dihedral angles: between the two faces at each of the 6 edges, from the face normals
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]  # face opposite vertex i, outward
    normals = []
    for i, j, k in faces:
        n = np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i])
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    dihedral = []
    for a in range(4):
        for b in range(a + 1, 4):
            cos = -np.einsum("ij,ij->i", normals[a], normals[b])
            dihedral.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    dihedral = np.stack(dihedral, axis=1)
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    length = np.stack([np.linalg.norm(p[:, i] - p[:, j], axis=1) for i, j in edges], axis=1)
    # circumradius: |a^2 (b x c) + b^2 (c x a) + c^2 (a x b)| / (12 V)
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    num = (
        (a * a).sum(1)[:, None] * np.cross(b, c)
        + (b * b).sum(1)[:, None] * np.cross(c, a)
        + (c * c).sum(1)[:, None] * np.cross(a, b)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = np.linalg.norm(num, axis=1) / (12.0 * np.abs(vol))
        ratio = circum / length.min(axis=1)
    return {
        "tetrahedra": int(len(tets)),
        "min_volume_mm3": float(vol.min()) if len(vol) else 0.0,
        "volume_mm3": float(vol.sum()),
        "min_dihedral_deg": float(dihedral.min()) if len(vol) else 0.0,
        "max_dihedral_deg": float(dihedral.max()) if len(vol) else 0.0,
        "min_dihedral_p01_deg": float(np.percentile(dihedral.min(axis=1), 1)) if len(vol) else 0.0,
        "max_radius_edge_ratio": float(np.max(ratio)) if len(vol) else 0.0,
        "radius_edge_ratio_p99": float(np.percentile(ratio, 99)) if len(vol) else 0.0,
        "mean_radius_edge_ratio": float(np.mean(ratio)) if len(vol) else 0.0,
        "mean_edge_mm": float(length.mean()) if len(vol) else 0.0,
    }


def _surface_into_gmsh(gmsh, points, tris):
    gmsh.model.add("capped")
    gmsh.model.addDiscreteEntity(2, 1)
    gmsh.model.mesh.addNodes(2, 1, np.arange(1, len(points) + 1), points.ravel())
    gmsh.model.mesh.addElementsByType(1, 2, [], (tris + 1).ravel())


#: nodes per element of gmsh's element types used here (2 triangle, 3 quadrangle, 4 tetrahedron,
#: 6 prism)
_NODES = {2: 3, 3: 4, 4: 4, 6: 6}


def _nearest_label(gmsh, tag, tree, labels) -> int:
    """The face label of the input triangles nearest the centroids of a gmsh surface's
    elements (all of them must agree)."""
    node_tags, coords, _ = gmsh.model.mesh.getNodes(2, tag, includeBoundary=True)
    pos = np.zeros((int(node_tags.max()) + 1, 3))
    pos[node_tags.astype(np.int64)] = coords.reshape(-1, 3)
    types, _, nodes = gmsh.model.mesh.getElements(2, tag)
    centroids = [
        pos[np.asarray(el, dtype=np.int64).reshape(-1, _NODES[int(t)])].mean(axis=1)
        for t, el in zip(types, nodes, strict=True)
    ]
    if not centroids:
        raise ValueError(f"surface {tag} has no elements")
    _, j = tree.query(np.concatenate(centroids))
    found = np.unique(labels[j])
    if len(found) != 1:
        raise ValueError(f"a surface patch covers faces {found.tolist()}")
    return int(found[0])


def _classified(gmsh, points, tris, angle) -> list[int]:
    """A fresh gmsh model of the discrete surface split into patches at ``angle`` and
    parametrised; the patches' tags."""
    gmsh.clear()
    _surface_into_gmsh(gmsh, points, tris)
    gmsh.model.mesh.classifySurfaces(np.radians(angle), True, True, np.pi)
    gmsh.model.mesh.createGeometry()
    return [tag for _, tag in gmsh.model.getEntities(2)]


def _parametrised(gmsh, points, tris, labels, tree) -> dict[int, int]:
    """A fresh gmsh model of the capped surface split into patches gmsh can parametrise, at the
    first angle of :data:`FEATURE_ANGLES` that works; each patch's face label."""
    errors = []
    for angle in FEATURE_ANGLES:
        try:
            patches = _classified(gmsh, points, tris, angle)
            return {tag: _nearest_label(gmsh, tag, tree, labels) for tag in patches}
        except Exception as exc:
            errors.append(f"{angle:g} deg: {exc}")
    raise ValueError("gmsh cannot parametrise the capped surface (" + "; ".join(errors) + ")")


def _geometry(gmsh, points, tris, labels, tree) -> dict[int, int]:
    """A fresh gmsh model of the volume inside the surface: its patches
    (:func:`_parametrised`) and a volume inside them. Returns each patch's face label."""
    patch_label = _parametrised(gmsh, points, tris, labels, tree)
    gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop(sorted(patch_label))])
    gmsh.model.geo.synchronize()
    return patch_label


def _geometry_with_layers(
    gmsh, points, tris, labels, tree, heights, wall, smoothing: int | None
) -> dict[int, int]:
    """A fresh gmsh model with boundary layers: the capped surface is split into patches and
    parametrised as :func:`_geometry` does (the wall alone, open at its ends, fails to
    parametrise on shapes the capped surface passes), the wall patches' mesh is extruded inward
    into prism layers of the cumulative ``heights`` (gmsh's ``extrudeBoundaryLayer``), along the
    wall's smoothed vertex normals (``smoothing`` passes, None: gmsh's own), the caps are removed
    and the core closed by a plane surface in each end's hole. Returns the wall patches' face
    label; the faces where the layers meet the ends, and the plane surfaces in them, are
    labelled once meshed (:func:`_read_mesh`)."""
    if smoothing is not None:
        wall_tris = tris[labels == wall]
        used = np.unique(wall_tris)
        remap = np.full(len(points), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        q, t = points[used], remap[wall_tris]
        normals = smooth_normals(q, t, smoothing)
        data = np.concatenate(
            [q[t].transpose(0, 2, 1).reshape(-1, 9), normals[t].reshape(-1, 9)], axis=1
        ).ravel()
    patch_label = _parametrised(gmsh, points, tris, labels, tree)
    walls = [t for t, lab in patch_label.items() if lab == wall]
    caps = [t for t, lab in patch_label.items() if lab != wall]
    gmsh.option.setNumber("Geometry.ExtrudeReturnLateralEntities", 0)
    view = -1  # gmsh's own normals: the mean of the remeshed triangles' round each node
    if smoothing is not None:
        view = gmsh.view.add("normals")
        gmsh.view.addListData(view, "VT", len(t), data)
        view = gmsh.view.getIndex(view)
    out = gmsh.model.geo.extrudeBoundaryLayer(
        [(2, w) for w in walls], [1] * len(heights), [-h for h in heights], True, viewIndex=view
    )
    top = [tag for dim, tag in out if dim == 2]
    gmsh.model.geo.synchronize()
    gmsh.model.removeEntities([(2, c) for c in caps])
    holes = [abs(tag) for _, tag in gmsh.model.getBoundary([(2, t) for t in top])]
    plugs = [gmsh.model.geo.addPlaneSurface([lp]) for lp in gmsh.model.geo.addCurveLoops(holes)]
    gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop(top + plugs)])
    gmsh.model.geo.synchronize()
    return {w: int(wall) for w in walls}


def _boundary_surfaces(gmsh) -> list[int]:
    """The surfaces of the current model that bound one volume only (the others are inside)."""
    return [
        tag
        for _, tag in gmsh.model.getEntities(2)
        if len(gmsh.model.getAdjacencies(2, tag)[0]) == 1
    ]


def _read_mesh(gmsh, patch_label, cap_tree, cap_labels):
    """The mesh gmsh made: points, tetrahedra, prisms (VTK's order) and the boundary's
    triangles and quadrilaterals with their face labels. A boundary surface that is not one of
    ``patch_label``'s takes the label of the input cap triangles nearest it."""
    node_tags, coords, _ = gmsh.model.mesh.getNodes()
    index = np.zeros(int(node_tags.max()) + 1, dtype=np.int64)
    index[node_tags.astype(np.int64)] = np.arange(len(node_tags))
    pts = coords.reshape(-1, 3)

    def elements(tag, kind):
        tags = gmsh.model.mesh.getElementsByType(kind, tag)[1]
        return index[np.asarray(tags, dtype=np.int64).reshape(-1, _NODES[kind])]

    tets = elements(-1, 4)
    prisms = elements(-1, 6)[:, PRISM_GMSH_VTK]
    faces = {3: ([], []), 4: ([], [])}
    for tag in _boundary_surfaces(gmsh):
        lab = patch_label.get(tag)
        if lab is None:
            lab = _nearest_label(gmsh, tag, cap_tree, cap_labels)
        for kind, n in ((2, 3), (3, 4)):
            el = elements(tag, kind)
            faces[n][0].append(el)
            faces[n][1].append(np.full(len(el), lab, dtype=np.int32))
    (tri, tri_ids), (quad, quad_ids) = (
        (
            np.concatenate(faces[n][0]) if faces[n][0] else np.zeros((0, n), np.int64),
            np.concatenate(faces[n][1]) if faces[n][1] else np.zeros(0, np.int32),
        )
        for n in (3, 4)
    )
    return pts, tets, prisms, tri, tri_ids, quad, quad_ids


def _mesh_volume(gmsh, read, failures, algorithm, size):
    """Mesh the current gmsh model; the mesh (``read()``) and how it was made, or None (the
    failure noted)."""
    try:
        with _quiet_output():
            gmsh.model.mesh.generate(3)
        mesh = read()
        if len(mesh[1]) == 0:
            raise ValueError("no tetrahedra")
    except Exception as exc:  # gmsh raises a bare Exception with its last error
        failures.append(f"{ALGORITHMS[algorithm]} at {size:.2g} mm: {exc}")
        return None
    return (*mesh, algorithm, size)


def _onto_cap_planes(pts, points, tris, labels, wall, boundary, ids, quads, quad_ids):
    """The mesh's points with those of each cap face moved onto the input cap's plane.

    gmsh extrudes the layers along its vertex normals, averaged over the remeshed wall
    triangles round each vertex; where the wall meets a cap these lean out of the cap's plane
    (by 0.03 mm at the top of 0.73 mm of layers in a 5 mm tube meshed at 2 mm), and so do the
    layers' end faces. Their points are put back in the plane; the moves are along it, a
    fraction of the layers' height, and the checks that follow re-measure every element."""
    pts = pts.copy()
    for lab in np.unique(labels):
        if lab == wall:
            continue
        q = points[np.unique(tris[labels == lab])]
        centre = q.mean(axis=0)
        normal = np.linalg.svd(q - centre, full_matrices=False)[2][2]
        on = np.unique(
            np.concatenate([boundary[ids == lab].ravel(), quads[quad_ids == lab].ravel()])
        )
        pts[on] -= np.outer((pts[on] - centre) @ normal, normal)
    return pts


def _mesh_sizes(
    gmsh,
    points,
    tris,
    labels,
    wall,
    heights,
    smoothing,
    edge_size,
    min_radius,
    failures,
    tree,
    cap_tree,
    cap_labels,
):
    """The first mesh gmsh makes over the sizes of :func:`_sizes` and the 3D algorithms, with
    the boundary layers of ``heights`` (none if empty); None if none (the failures noted).
    With layers, HXT at the asked size alone: where it fails, the volume is meshed without
    layers next, and trying the other algorithm and size with layers first made a shape gmsh
    refuses cost up to 12 gmsh runs."""
    tries = [(h, a) for h in _sizes(edge_size, min_radius) for a in ALGORITHMS]
    for size, algorithm in tries[:1] if heights else tries:
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.2 * size)
        gmsh.option.setNumber("Mesh.Algorithm3D", algorithm)
        try:
            if heights:
                patch_label = _geometry_with_layers(
                    gmsh, points, tris, labels, tree, heights, wall, smoothing
                )
            else:
                patch_label = _geometry(gmsh, points, tris, labels, tree)
        except ValueError as exc:  # no angle works: no size or algorithm will either
            failures.append(str(exc))
            return None
        result = _mesh_volume(
            gmsh,
            lambda pl=patch_label: _read_mesh(gmsh, pl, cap_tree, cap_labels),
            failures,
            algorithm,
            size,
        )
        if result is not None:
            return (*result, heights)
    return None


def tetrahedralize(
    points: np.ndarray,
    tris: np.ndarray,
    labels: np.ndarray,
    edge_size: float = 1.0,
    *,
    layers: int = 0,
    first_layer: float | None = None,
    growth: float = 1.2,
    wall: int = 1,
    threads: int = 1,
    optimize: bool = True,
    curvature: int = 0,
    min_radius: float | None = None,
) -> VolumeMesh:
    """A volume mesh of the inside of a closed, outward-oriented, labelled surface: tetrahedra,
    and prism layers along the wall when ``layers`` > 0.

    Parameters
    ----------
    points, tris : arrays (n, 3) float and (m, 3) int
        The closed surface.
    labels : int array (m,)
        The face label of each triangle (``CellEntityIds``); the boundary of the volume mesh
        carries them.
    edge_size : float
        Target edge length (mm) on the surface and inside (gmsh ``Mesh.MeshSizeMax``; the
        minimum is a fifth of it).
    layers : int
        Boundary-layer prisms along the wall (label ``wall``): that many layers, the first
        ``first_layer`` mm thick (default a tenth of ``edge_size``), each next ``growth`` times
        thicker. The caps are planes at the ends of flow extensions, where the wall meets them
        at a right angle: the layers' end faces then lie in the caps' planes.
    threads : int
        gmsh threads (1 for one core per case on the dask workers).
    optimize : bool
        gmsh's tetrahedron optimisation after meshing.
    curvature : int
        When > 0, the surface's edges are also at most 2 pi R / ``curvature`` where its radius
        of curvature is R (gmsh ``Mesh.MeshSizeFromCurvature``).
    min_radius : float, optional
        The thinnest end's radius (mm): when meshing at ``edge_size`` fails, it is tried again at
        a size that puts :data:`ROUND_EDGES` edges round that end.

    Raises
    ------
    ValueError
        No feature angle gives patches gmsh can parametrise, or gmsh fails to mesh; the message
        lists each attempt's failure.
    """
    import gmsh
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    labels = np.asarray(labels)
    tree = cKDTree(points[tris].mean(axis=1))
    caps = labels != wall
    cap_tree = cKDTree(points[tris[caps]].mean(axis=1)) if caps.any() else tree
    cap_labels = labels[caps] if caps.any() else labels
    gmsh_version = gmsh.__version__
    failures: list[str] = []
    result = None
    first = first_layer or 0.1 * edge_size
    steps = list(LAYER_TRIES) if layers else []
    steps.append((0.0, None, False))  # then no layers
    softened = None
    while steps:
        scale, smoothing, soften = steps.pop(0)
        h = scale * first
        heights = layer_heights(layers, h, growth) if h else []
        surface, surface_tree = points, tree
        if soften:  # the wall with its creases rounded
            if softened is None:
                softened = soften_creases(
                    points, tris, labels, wall, CREASE_ANGLE, CREASE_RADIUS * edge_size,
                    CREASE_PASSES,
                )[0]  # fmt: skip
            surface, surface_tree = softened, cKDTree(softened[tris].mean(axis=1))
        kept_surface = surface
        with _session(gmsh, threads, optimize, curvature):  # each try from a clean gmsh
            result = _mesh_sizes(
                gmsh,
                surface,
                tris,
                labels,
                wall,
                heights,
                smoothing,
                edge_size,
                min_radius,
                failures,
                surface_tree,
                cap_tree,
                cap_labels,
            )
        if result is None and heights:  # gmsh refused the layers: other ones too
            failures.append("so no boundary layers")
            steps = [(0.0, None, False)]
        elif result is not None and heights:
            normals = "gmsh's" if smoothing is None else f"{smoothing}-pass smoothed"
            normals += " normals of the wall with its creases rounded" if soften else " normals"
            worst = _positive_prism_parts(result[0], result[2])
            if (worst <= 0).any():
                failures.append(
                    f"{int((worst <= 0).sum())} prisms inverted with a first layer of {h:.3g} mm "
                    f"along {normals}"
                )
                result = None
                continue
            # The layers' end faces go back in the caps' planes; that move can invert a prism
            # at a cap's rim, so they are checked again where they end up.
            pts, tets, prisms, boundary, ids, quads, quad_ids, *rest = result
            pts = _onto_cap_planes(pts, points, tris, labels, wall, boundary, ids, quads, quad_ids)
            worst = _positive_prism_parts(pts, prisms)
            if (worst <= 0).any():
                failures.append(
                    f"{int((worst <= 0).sum())} prisms inverted once the layers' end faces were "
                    f"put in the caps' planes, with a first layer of {h:.3g} mm along {normals}"
                )
                result = None
                continue
            result = (pts, tets, prisms, boundary, ids, quads, quad_ids, *rest)
            break
        else:
            break
    if result is None:
        raise ValueError("gmsh could not mesh the volume (" + "; ".join(failures) + ")")
    pts, tets, prisms, boundary, ids, quads, quad_ids, algorithm, size, heights = result
    vol = signed_volumes(pts, tets)
    if len(vol) and np.median(vol) < 0:  # gmsh's order is the other handedness: VTK's is kept
        tets = tets[:, [0, 2, 1, 3]]
    if len(prisms) and np.median(prism_volumes(pts, prisms)[1]) < 0:
        prisms = prisms[:, _MIRROR]
    cells = [tets.ravel(), prisms.ravel(), boundary.ravel(), quads.ravel()]
    used = np.unique(np.concatenate(cells))
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vm = VolumeMesh(
        pts[used], remap[tets], remap[boundary], ids, remap[prisms], remap[quads], quad_ids
    ).renumbered()
    vm.mesher = f"gmsh {gmsh_version} {ALGORITHMS[algorithm]}"
    vm.edge_size = size
    vm.layers = tuple(heights)
    vm.notes = failures  # what was tried before, and why it was not kept
    moved = np.linalg.norm(kept_surface - points, axis=1)
    vm.wall_rounded = (int((moved > 0).sum()), float(moved.max(initial=0.0)))
    return vm
