"""Surface meshes as the pipeline needs them: cleaning, validation with clear errors, topology queries.

Pure functions on ``pyvista.PolyData``; reading and writing files lives in :mod:`ssm_lib.io.mesh_files`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ssm_lib.errors import SampleError, SampleWarning

# Bounding-box diagonals of adult thoracic aortas are about 150-400 mm (whole aortas up to ~800 mm).
# A diagonal under 2 therefore means metres, under 80 centimetres.
_UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MIN_POINTS = 1000


@dataclass(frozen=True)
class BoundaryLoop:
    """One closed boundary loop of an open surface.

    ``point_ids`` are ordered around the loop; ``center`` (mm) is the loop's centroid, ``normal``
    the unit normal of its best-fit plane pointing out of the vessel, ``radius`` (mm) the mean
    distance of the loop's points to the centre.
    """

    point_ids: np.ndarray
    center: np.ndarray
    normal: np.ndarray
    radius: float


def faces_array(mesh) -> np.ndarray:
    """Triangles of a triangle-only PolyData as an int array of shape (n_faces, 3)."""
    if mesh.n_cells == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return np.asarray(mesh.faces).reshape(-1, 4)[:, 1:].astype(np.int64)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (n_edges, 2) and how many triangles share each."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    n = np.int64(e.max()) + 1 if len(e) else np.int64(1)
    keys, counts = np.unique(e[:, 0].astype(np.int64) * n + e[:, 1], return_counts=True)
    return np.column_stack([keys // n, keys % n]), counts


def boundary_loops(mesh) -> list[BoundaryLoop]:
    """The ordered boundary loops of a manifold triangle surface (empty for a closed one)."""
    faces = faces_array(mesh)
    edges, counts = edge_face_counts(faces)
    bedges = edges[counts == 1]
    if len(bedges) == 0:
        return []
    nbr: dict[int, list[int]] = {}
    for a, b in bedges:
        nbr.setdefault(int(a), []).append(int(b))
        nbr.setdefault(int(b), []).append(int(a))
    pts = np.asarray(mesh.points, dtype=float)
    mesh_center = pts.mean(axis=0)
    loops, seen = [], set()
    for start in sorted(nbr):
        if start in seen:
            continue
        order, prev, cur = [start], -1, start
        seen.add(start)
        while True:
            nxt = [n for n in nbr[cur] if n != prev]
            if not nxt:
                break
            n = nxt[0]
            if n == start:
                break
            if n in seen:  # a pinched boundary (a vertex on two loops): stop this walk here
                break
            order.append(n)
            seen.add(n)
            prev, cur = cur, n
        ids = np.asarray(order, dtype=np.int64)
        p = pts[ids]
        c = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - c, full_matrices=False)
        normal = vt[-1]
        # Outward: away from the surface points near the loop (the vessel lies behind its end).
        near = pts[np.linalg.norm(pts - c, axis=1) < 3.0 * np.linalg.norm(p - c, axis=1).mean()]
        if np.dot(near.mean(axis=0) - c, normal) > 0 or (
            len(near) == 0 and np.dot(mesh_center - c, normal) > 0
        ):
            normal = -normal
        loops.append(BoundaryLoop(ids, c, normal, float(np.linalg.norm(p - c, axis=1).mean())))
    return loops


def component_sizes(mesh) -> np.ndarray:
    """Number of points in each connected component, largest first."""
    conn = mesh.connectivity("all")
    ids = np.asarray(conn.point_data["RegionId"])
    return np.sort(np.bincount(ids))[::-1]


def pieces_beyond(mesh, h: np.ndarray) -> np.ndarray:
    """Per vertex, which connected piece of the part of ``mesh`` beyond a plane it is in: ``h``
    the vertices' signed distances to the plane, the pieces the vertices with h > 0 joined by
    edges between two of them (labels shared by no vertex of h <= 0, which get their own)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    f = faces_array(mesh)
    beyond = np.asarray(h) > 0
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[beyond[e[:, 0]] & beyond[e[:, 1]]]
    n = len(beyond)
    _, lab = csgraph.connected_components(
        sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False
    )
    return lab


def keep_component_containing(mesh, point):
    """The component of ``mesh`` closest to ``point`` (mm), cleaned. Triangles count as
    connected through shared edges, not single vertices: a piece that touches the rest at one
    vertex (a pinch a cut can leave) is a component of its own and is dropped."""
    import pyvista as pv
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    mesh = mesh.connectivity("closest", closest_point=np.asarray(point, float)).clean()
    f = faces_array(mesh)
    e = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, inv = np.unique(e[:, 0].astype(np.int64) * mesh.n_points + e[:, 1], return_inverse=True)
    inv = inv.ravel()
    owner = np.tile(np.arange(len(f)), 3)
    order = np.argsort(inv, kind="stable")
    same = inv[order][1:] == inv[order][:-1]
    a, b = owner[order][:-1][same], owner[order][1:][same]
    n, label = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(len(f), len(f))), directed=False
    )
    if n == 1:
        return mesh
    near = mesh.find_closest_cell(np.asarray(point, float))
    keep = f[label == label[near]]
    out = pv.PolyData(
        np.asarray(mesh.points), np.column_stack([np.full(len(keep), 3), keep]).ravel()
    )
    for name in mesh.point_data:
        out.point_data[name] = np.asarray(mesh.point_data[name])
    return out.clean()


def clean_surface(mesh, sample: str):
    """Triangulate and clean a surface: merge duplicate points, drop degenerate cells, lines, verts."""
    import pyvista as pv

    if not isinstance(mesh, pv.PolyData):
        kind = type(mesh).__name__
        if (
            hasattr(mesh, "celltypes")
            and len(mesh.celltypes)
            and np.any(np.isin(np.asarray(mesh.celltypes), [10, 12, 13, 14, 24, 25]))
        ):
            raise SampleError(
                sample,
                f"not a surface: a volume mesh ({kind}) with 3-D cells",
                "export the outer surface (e.g. pyvista extract_surface) and give that",
            )
        mesh = mesh.extract_surface(algorithm="dataset_surface")
    pts = np.asarray(mesh.points)
    if mesh.n_points == 0:
        raise SampleError(sample, "the mesh has no points", "check the file is not empty")
    if not np.all(np.isfinite(pts)):
        bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
        raise SampleError(
            sample,
            f"{bad} points have NaN or infinite coordinates",
            "repair or re-export the mesh",
        )
    if mesh.GetNumberOfPolys() + mesh.GetNumberOfStrips() == 0:
        raise SampleError(
            sample,
            "no surface cells: the file holds no triangles or polygons "
            f"({mesh.n_lines} lines, {mesh.n_verts} vertices)",
            "give a triangulated surface mesh",
        )
    surf = mesh.triangulate().clean(tolerance=0.0)
    if surf.n_lines or surf.n_verts or surf.GetNumberOfStrips():
        surf = pv.PolyData(surf.points, surf.faces).clean(tolerance=0.0)
    if surf.n_cells == 0 or not surf.is_all_triangles:
        raise SampleError(
            sample, "no triangles after triangulation", "give a triangulated surface mesh"
        )
    return surf


def check_units(mesh, sample: str, units: str | None = None):
    """Return the mesh in mm: rescaled by ``units`` if given, else refused when its size says m or cm."""
    if units is not None:
        if units not in _UNIT_SCALE:
            raise SampleError(sample, f"unknown units {units!r}", "use one of mm, cm, m")
        return mesh.scale(_UNIT_SCALE[units], inplace=False) if units != "mm" else mesh
    b = np.asarray(mesh.bounds).reshape(3, 2)
    diag = float(np.linalg.norm(b[:, 1] - b[:, 0]))
    if diag < 2.0:
        guess = "metres"
    elif diag < 80.0:
        guess = "centimetres"
    else:
        return mesh
    raise SampleError(
        sample,
        f"the mesh is {diag:.3g} units across, which says {guess}, not mm (an aorta is ~150-800 mm)",
        f"pass units={'m' if guess == 'metres' else 'cm'} to rescale, or units='mm' to accept it",
    )


def validate_surface(
    mesh,
    sample: str,
    *,
    units: str | None = None,
    keep_largest: bool = False,
    min_points: int = MIN_POINTS,
):
    """Clean a surface and check it is usable: one manifold triangle surface in mm.

    Returns the cleaned, triangle-only ``PolyData`` in mm. Raises :class:`SampleError` naming the
    sample for: not a surface, no triangles, NaN/inf coordinates, non-manifold edges, several
    components (unless ``keep_largest``, which warns and keeps the largest), sizes that say m or cm
    (unless ``units`` is given), fewer than ``min_points`` vertices.
    """
    surf = clean_surface(mesh, sample)
    surf = check_units(surf, sample, units)
    if surf.n_points < min_points:
        raise SampleError(
            sample,
            f"only {surf.n_points} vertices (at least {min_points} are needed "
            "to resolve the head vessels)",
            "give a finer mesh (e.g. remesh to ~1 mm edges)",
        )
    _, counts = edge_face_counts(faces_array(surf))
    nonmanifold = int(np.count_nonzero(counts > 2))
    if nonmanifold:
        raise SampleError(
            sample,
            f"{nonmanifold} non-manifold edges (shared by more than two triangles)",
            "repair the mesh (e.g. pymeshfix or Meshmixer) and give it again",
        )
    sizes = component_sizes(surf)
    if len(sizes) > 1:
        if not keep_largest:
            raise SampleError(
                sample,
                f"{len(sizes)} separate components (sizes {sizes[:5].tolist()} points)",
                "remove the extra pieces, or allow keep_largest to keep the largest",
            )
        warnings.warn(
            SampleWarning(
                f"{sample}: kept the largest of {len(sizes)} components "
                f"({sizes[0]} of {sizes.sum()} points)"
            ),
            stacklevel=2,
        )
        surf = surf.connectivity("largest").clean()
    return surf


def split_boundary_ears(mesh):
    """A copy of ``mesh`` where no triangle has all three vertices on the boundary: each such
    "ear" has its interior edge split at the midpoint (the ear and its neighbour across that
    edge become four triangles). New points are appended, so point ids stay valid. A map that
    fixes every boundary vertex (the (xi, eta) map fixes eta on the end loops) would flatten an
    ear to zero area."""
    import pyvista as pv

    f = faces_array(mesh).copy()
    pts = np.asarray(mesh.points, float)
    edges, counts = edge_face_counts(f)
    on_boundary = np.zeros(len(pts), bool)
    on_boundary[edges[counts == 1].ravel()] = True
    boundary_edge = {tuple(e) for e in edges[counts == 1]}
    ears = np.flatnonzero(on_boundary[f].all(axis=1))
    if len(ears) == 0:
        return mesh.copy()
    new_pts, out, dead = [], [], set()
    edge_faces: dict[tuple, list[int]] = {}
    for k, t in enumerate(f):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(k)
    for k in ears:
        if k in dead:
            continue
        t = f[k]
        inner = [
            (a, b)
            for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
            if (min(a, b), max(a, b)) not in boundary_edge
        ]
        if len(inner) != 1:
            continue  # an isolated triangle or one with three interior edges: leave it
        a, b = inner[0]
        other = [j for j in edge_faces[(min(a, b), max(a, b))] if j != k]
        if not other or other[0] in dead:
            continue
        j = other[0]
        m_id = len(pts) + len(new_pts)
        new_pts.append(0.5 * (pts[a] + pts[b]))
        for tri in (f[k], f[j]):
            u, v = int(a), int(b)
            i = list(tri)
            # the triangle's own direction along the split edge keeps its orientation
            ia, ib = i.index(u), i.index(v)
            if (ib - ia) % 3 != 1:
                u, v = v, u
                ia, ib = ib, ia
            c = i[(ib + 1) % 3]
            out += [[u, m_id, c], [m_id, v, c]]
        dead.update((k, j))
    keep = np.array([k for k in range(len(f)) if k not in dead], dtype=np.int64)
    faces = np.vstack([f[keep], np.asarray(out, dtype=np.int64).reshape(-1, 3)])
    result = pv.PolyData(
        np.vstack([pts, np.asarray(new_pts).reshape(-1, 3)]),
        np.column_stack([np.full(len(faces), 3), faces]).ravel(),
    )
    for name in mesh.point_data:
        v = np.asarray(mesh.point_data[name])
        extra = np.zeros((len(new_pts),) + v.shape[1:], dtype=v.dtype)
        result.point_data[name] = np.concatenate([v, extra])
    return result


#: the VTK XML files :func:`save_mesh` writes itself, by suffix
_XML_WRITERS = {".vtp": "vtkXMLPolyDataWriter", ".vtu": "vtkXMLUnstructuredGridWriter"}


#: VTK XML compression: the compressor's VTK class, its level and the block size (bytes). LZMA
#: in 1 MB blocks, on the demo's first CFD volume mesh (0.87 million cells): 8.72 -> 6.54 MB
#: against zlib's 32 kB blocks, in 2.8 s instead of 1.0 s, and read back in 0.45 s instead of
#: 0.15 (VTK, ParaView and meshio read both)
_COMPRESSORS = {
    "zlib": ("vtkZLibDataCompressor", 5, None),
    "lzma": ("vtkLZMADataCompressor", 1, 1 << 20),
}


def save_mesh(mesh, path, float32: bool = False, compressor: str = "zlib"):
    """Write ``mesh`` to ``path`` (format from the suffix). VTK XML (``.vtp``, ``.vtu``) is
    written as raw appended binary, compressed (``compressor``: ``"zlib"``, or ``"lzma"`` for
    large files written once and read rarely, a quarter smaller and nearly three times slower
    to write; :data:`_COMPRESSORS`): pyvista's ``save`` encodes it in base64, a third larger for
    the same values, which every VTK reader reads either way. ``float32``: points and float64
    fields written as float32 (VTK's default precision). Other suffixes go through pyvista."""
    from pathlib import Path

    import vtk

    path = Path(path)
    if compressor not in _COMPRESSORS:
        raise ValueError(f"compressor={compressor!r}: choose one of {sorted(_COMPRESSORS)}")
    if float32:
        mesh = mesh.copy()
        mesh.points = np.asarray(mesh.points, dtype=np.float32)
        for data in (mesh.point_data, mesh.cell_data):
            for key in list(data.keys()):
                if data[key].dtype == np.float64:
                    data[key] = data[key].astype(np.float32)
    writer_name = _XML_WRITERS.get(path.suffix.lower())
    if writer_name is None:
        mesh.save(path)
        return path
    if not path.parent.is_dir():  # VTK would log an error and report success
        raise FileNotFoundError(f"cannot write {path}: the folder {path.parent} does not exist")
    writer = getattr(vtk, writer_name)()
    writer.SetFileName(str(path))
    writer.SetInputData(mesh)
    writer.SetDataModeToAppended()
    writer.EncodeAppendedDataOff()
    kind, level, block = _COMPRESSORS[compressor]
    packer = getattr(vtk, kind)()
    packer.SetCompressionLevel(level)
    writer.SetCompressor(packer)
    if block:
        writer.SetBlockSize(block)
    if writer.Write() != 1 or writer.GetErrorCode():
        raise OSError(f"VTK could not write {path} (error code {writer.GetErrorCode()})")
    return path
