"""Surface meshes as the pipeline needs them: cleaning, validation with clear errors, topology queries.

Pure functions on ``pyvista.PolyData``; reading and writing files lives in :mod:`ssm_lib.mesh_io`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ssm_lib.errors import SampleError

STAGE = "cohort"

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
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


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


def keep_component_containing(mesh, point):
    """The connected component of ``mesh`` closest to ``point`` (mm), cleaned."""
    return mesh.connectivity("closest", closest_point=np.asarray(point, float)).clean()


def clean_surface(mesh, sample: str):
    """Triangulate and clean a surface: merge duplicate points, drop degenerate cells, lines, verts."""
    import pyvista as pv

    if not isinstance(mesh, pv.PolyData):
        kind = type(mesh).__name__
        if hasattr(mesh, "celltypes") and len(mesh.celltypes) and np.any(
            np.isin(np.asarray(mesh.celltypes), [10, 12, 13, 14, 24, 25])
        ):
            raise SampleError(
                sample, STAGE, f"not a surface: a volume mesh ({kind}) with 3-D cells",
                "export the outer surface (e.g. pyvista extract_surface) and give that",
            )
        mesh = mesh.extract_surface(algorithm="dataset_surface")
    pts = np.asarray(mesh.points)
    if mesh.n_points == 0:
        raise SampleError(sample, STAGE, "the mesh has no points", "check the file is not empty")
    if not np.all(np.isfinite(pts)):
        bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
        raise SampleError(
            sample, STAGE, f"{bad} points have NaN or infinite coordinates",
            "repair or re-export the mesh",
        )
    if mesh.GetNumberOfPolys() + mesh.GetNumberOfStrips() == 0:
        raise SampleError(
            sample, STAGE, "no surface cells: the file holds no triangles or polygons "
            f"({mesh.n_lines} lines, {mesh.n_verts} vertices)", "give a triangulated surface mesh",
        )
    surf = mesh.triangulate().clean(tolerance=0.0)
    if surf.n_lines or surf.n_verts or surf.GetNumberOfStrips():
        surf = pv.PolyData(surf.points, surf.faces).clean(tolerance=0.0)
    if surf.n_cells == 0 or not surf.is_all_triangles:
        raise SampleError(sample, STAGE, "no triangles after triangulation",
                          "give a triangulated surface mesh")
    return surf


def check_units(mesh, sample: str, units: str | None = None):
    """Return the mesh in mm: rescaled by ``units`` if given, else refused when its size says m or cm."""
    if units is not None:
        if units not in _UNIT_SCALE:
            raise SampleError(sample, STAGE, f"unknown units {units!r}", "use one of mm, cm, m")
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
        sample, STAGE,
        f"the mesh is {diag:.3g} units across, which says {guess}, not mm (an aorta is ~150-800 mm)",
        f"pass units={'m' if guess == 'metres' else 'cm'} to rescale, or units='mm' to accept it",
    )


def validate_surface(mesh, sample: str, *, units: str | None = None, keep_largest: bool = False,
                     min_points: int = MIN_POINTS):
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
            sample, STAGE, f"only {surf.n_points} vertices (at least {min_points} are needed "
            "to resolve the head vessels)", "give a finer mesh (e.g. remesh to ~1 mm edges)",
        )
    _, counts = edge_face_counts(faces_array(surf))
    nonmanifold = int(np.count_nonzero(counts > 2))
    if nonmanifold:
        raise SampleError(
            sample, STAGE, f"{nonmanifold} non-manifold edges (shared by more than two triangles)",
            "repair the mesh (e.g. pymeshfix or Meshmixer) and give it again",
        )
    sizes = component_sizes(surf)
    if len(sizes) > 1:
        if not keep_largest:
            raise SampleError(
                sample, STAGE, f"{len(sizes)} separate components (sizes {sizes[:5].tolist()} "
                "points)", "remove the extra pieces, or allow keep_largest to keep the largest",
            )
        warnings.warn(f"[{STAGE}] {sample}: kept the largest of {len(sizes)} components "
                      f"({sizes[0]} of {sizes.sum()} points)", stacklevel=2)
        surf = surf.connectivity("largest").clean()
    return surf
