"""Shapes as meshes: grid shapes to PolyData, their ostium contours (GSDF zero level sets) and a
plausibility check; generation of new shapes from mode weights (stage 12).

Plausibility (:func:`check_plausible`) is checked on the grid's structure (rings of constant eta,
eta-major vertex order as in :func:`ssm_lib.geometry.remesh.grid`) plus one global test:

- finite coordinates and GSDF;
- **positive radius**: every ring point is farther than ``min_radius`` from its ring's centroid;
- **consistent winding**: each ring, projected on its best-fit plane (normal oriented along the
  tube, from the previous ring's centroid to the next one's), turns the same way as the others;
- **no sign change of the radius between rings**: the radial vectors (point minus ring centroid)
  of the same xi on consecutive rings point to the same side (a ring pushed through the axis,
  i.e. a negative radius, or a twist of more than 90 degrees between rings, fails this);
- **simple rings**: each projected ring is a simple polygon (no two of its edges cross);
- **rings do not cross**: along every xi line the step to the next ring goes forward along the
  tube (positive along the ring's oriented plane normal), so consecutive rings do not fold over
  each other, as on the inner side of a bend tighter than the tube's radius;
- **no self-intersection** (global): no two triangles that share no vertex intersect, tested
  with a sphere-tree broad phase (a KD-tree of triangle centroids) and an exact edge-triangle
  test; it catches parts of the tube far apart along it that touch (coplanar overlaps are not
  tested: they have measure zero for generated shapes).

The ring checks are local, cheap and name the rings (eta) at fault; they assume consecutive
rings are close (the tube turns by much less than 90 degrees from one ring to the next, true for
any usable grid). The triangle test is the only one that sees distant parts touching. About
0.2 s for a 100 x 100 grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ssm_lib.geometry.intersect import self_intersections
from ssm_lib.geometry.mesh import faces_array

__all__ = [
    "check_plausible",
    "contour_hausdorff",
    "contour_loops",
    "densify",
    "generate_shapes",
    "line_segments",
    "ostium_hausdorff",
    "seam_points",
    "self_intersections",
    "shape_mesh",
    "vessel_tubes",
    "whole_mesh",
    "zero_level_set",
]


def shape_mesh(
    values: np.ndarray, grid_faces: np.ndarray, fields: Sequence[str] = ("x", "y", "z", "gsdf")
):
    """A grid shape as a mesh.

    Parameters
    ----------
    values : ndarray of shape (n_vertices, n_fields)
        x, y, z (mm) then point fields (default gsdf, mm).
    grid_faces : int ndarray of shape (n_face, 3)
    fields : sequence of str
        Names of the columns; the first three are the coordinates.

    Returns
    -------
    pyvista.PolyData with the columns after the third as point fields (e.g. ``gsdf``).
    """
    import pyvista as pv

    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != len(fields) or values.shape[1] < 3:
        raise ValueError(
            f"values must have shape (n_vertices, {len(fields)}) for fields "
            f"{list(fields)}, got {values.shape}"
        )
    faces = np.asarray(grid_faces, dtype=np.int64)
    mesh = pv.PolyData.from_regular_faces(np.ascontiguousarray(values[:, :3]), faces)
    for i, name in enumerate(fields[3:], start=3):
        mesh.point_data[name] = values[:, i].copy()
    return mesh


def vessel_tubes(values: np.ndarray, n_parent: int, slots: Sequence[str], k: int) -> list:
    """The head vessels of a whole-aorta model shape as :class:`ssm_lib.geometry.whole.Tube`
    (its rows after the parent grid's ``n_parent``: ``k`` of x, y, z, radius per slot)."""
    from ssm_lib.geometry.whole import Tube

    v = np.asarray(values, dtype=np.float64)
    rows = [v[n_parent + j * k : n_parent + (j + 1) * k] for j in range(len(slots))]
    return [Tube(b, r[:, :3], r[:, 3]) for b, r in zip(slots, rows, strict=True)]


#: the fillet lengths (in each vessel's first radii) :func:`whole_mesh` tries, in order
FILLET_LENGTHS = (1.0, 2.0, 3.0)


def whole_mesh(
    values: np.ndarray,
    grid_faces: np.ndarray,
    n_xi: int,
    n_parent: int,
    slots: Sequence[str],
    k: int,
    **kw,
):
    """A whole-aorta model shape (its rows: the parent grid's ``n_parent``, then ``k`` points of
    x, y, z, radius per slot of ``slots``) as one labelled surface
    (:func:`ssm_lib.geometry.whole.whole_surface`, ``kw`` passed on). A lofted surface whose
    triangles near the ostia cross (:func:`self_intersections`: a fillet folded through its
    tube or the wall) is made again with the longer fillets of :data:`FILLET_LENGTHS`;
    ``fillet=`` fixes one."""
    from ssm_lib.geometry.whole import whole_surface

    values = np.asarray(values, dtype=np.float64)
    tubes = vessel_tubes(values, n_parent, slots, k)
    kw.setdefault("gsdf", values[:n_parent, 3])  # the vessels join the parent at its ostia
    if "fillet" in kw:
        return whole_surface(values[:n_parent, :3], grid_faces, n_xi, tubes, **kw)
    # a lofted vessel whose fillet folds through its tube or the wall (an ostium reaching far
    # up the vessel's side) is lofted again with a longer fillet; the first whose triangles near
    # the ostia do not cross is kept, else the one with the fewest
    best = None
    for fillet in FILLET_LENGTHS:
        surf = whole_surface(values[:n_parent, :3], grid_faces, n_xi, tubes, fillet=fillet, **kw)
        if "loft" not in str(surf.field_data["route"][0]):
            return surf  # the boolean route has no fillet length
        crossing = len(self_intersections(*_near_ostia(surf, tubes, fillet)))
        if best is None or crossing < best[0]:
            best = (crossing, surf)
        if crossing == 0:
            break
    return best[1]


def _near_ostia(surf, tubes, fillet: float, reach: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The points and the triangles of a whole surface where a fillet of ``fillet`` first radii
    can fold: those within one more first radius plus ``reach`` mm of a vessel's first point
    (the fillet and the tube's first rings beyond it, and the wall round them; cheaper to test
    than all)."""
    pts = np.asarray(surf.points)
    tri = surf.regular_faces
    centre = pts[tri].mean(axis=1)
    near = np.zeros(len(tri), bool)
    for t in tubes:
        ball = reach + (fillet + 1.0) * float(t.radius[0])
        near |= np.linalg.norm(centre - np.asarray(t.points[0]), axis=1) < ball
    return pts, tri[near]


def whole_problems(mesh, n_ends: int) -> list[str]:
    """What is wrong with a whole-aorta surface ([] when nothing): an edge of more than two
    triangles, a number of open ends other than ``n_ends``, more than one piece, or triangles
    crossing each other (:func:`self_intersections`, an independent triangle-triangle test)."""
    from ssm_lib.geometry.mesh import boundary_loops, edge_face_counts

    f = np.asarray(mesh.regular_faces)
    out = []
    _, counts = edge_face_counts(f)
    if counts.size and counts.max() > 2:
        out.append(f"whole surface: {int((counts > 2).sum())} edges with more than two triangles")
    ends = len(boundary_loops(mesh))
    if ends != n_ends:
        out.append(f"whole surface: {ends} open ends, expected {n_ends}")
    pieces = int(mesh.connectivity().cell_data["RegionId"].max()) + 1 if mesh.n_cells else 0
    if pieces != 1:
        out.append(f"whole surface: {pieces} pieces")
    crossing = len(self_intersections(np.asarray(mesh.points), f))
    if crossing:
        out.append(f"whole surface: {crossing} pairs of triangles cross")
    return out


def zero_level_set(mesh, field: str = "gsdf"):
    """The ostium contours: the zero level set of ``field`` as closed polylines.

    Linear interpolation along the mesh edges (``vtkContourFilter``), the segments joined into
    polylines (``vtkStripper``). On the periodic grid mesh a contour that crosses the seam stays
    one closed polyline. Returns an empty PolyData when the field does not change sign.
    """
    import pyvista as pv

    if field not in mesh.point_data:
        raise ValueError(f"the mesh has no point field {field!r}")
    s = np.asarray(mesh.point_data[field])
    if mesh.n_points == 0 or not (s.min() <= 0.0 <= s.max()) or np.all(s == 0):
        return pv.PolyData()
    con = mesh.contour([0.0], scalars=field)
    if con.n_points == 0:
        return pv.PolyData()
    return con.strip(join=True, max_length=10**7)


def line_segments(poly) -> np.ndarray:
    """All line segments (n, 2, 3) of a PolyData of lines/polylines."""
    if poly.n_points == 0 or poly.n_lines == 0:
        return np.zeros((0, 2, 3))
    lines = np.asarray(poly.lines)
    pts = np.asarray(poly.points)
    segs, i = [], 0
    while i < len(lines):
        n = int(lines[i])
        ids = lines[i + 1 : i + 1 + n]
        if n >= 2:
            segs.append(np.stack([pts[ids[:-1]], pts[ids[1:]]], axis=1))
        i += n + 1
    return np.concatenate(segs) if segs else np.zeros((0, 2, 3))


def densify(segs: np.ndarray, step: float) -> np.ndarray:
    """Points along line segments (n, 2, 3): each one's ends and points at most ``step`` mm
    apart between them."""
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    n = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(segs)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / n[seg]
    pts = segs[seg, 0] + t[:, None] * (segs[seg, 1] - segs[seg, 0])
    return np.concatenate([pts, segs[:, 1]])


def contour_hausdorff(a, b, step: float = 0.05) -> float:
    """Hausdorff distance (mm) between two sets of polylines (e.g. :func:`zero_level_set`).

    Both are resampled every ``step`` mm or finer, so the result is within ``step / 2`` of the
    continuous Hausdorff distance. 0 when both are empty, inf when exactly one is.
    """
    sa, sb = line_segments(a), line_segments(b)
    if len(sa) == 0 and len(sb) == 0:
        return 0.0
    if len(sa) == 0 or len(sb) == 0:
        return float("inf")
    pa, pb = densify(sa, step), densify(sb, step)
    dab = cKDTree(pb).query(pa)[0].max()
    dba = cKDTree(pa).query(pb)[0].max()
    return float(max(dab, dba))


def contour_loops(contour, step: float = 0.1) -> list[np.ndarray]:
    """The connected pieces of a GSDF zero contour (:func:`zero_level_set`), each as points
    every ``step`` mm along it: one array per ostium."""
    if contour.n_cells == 0:
        return []
    pieces = contour.connectivity()
    region = np.asarray(pieces.cell_data["RegionId"])
    out = []
    for r in np.unique(region):
        part = pieces.extract_cells(np.flatnonzero(region == r)).extract_surface(algorithm=None)
        pts = densify(line_segments(part), step)
        if len(pts):
            out.append(pts)
    return out


def seam_points(whole, label: int, step: float = 0.1) -> np.ndarray:
    """Points every ``step`` mm along the edges where vessel ``label``'s triangles meet the
    parent's (label 0) on a whole surface (:func:`whole_mesh`); none when they do not meet (a
    vessel that leaves another, as the LCCA of a bovine arch leaves the BCA)."""
    tri, lab = whole.regular_faces, np.asarray(whole.cell_data["label"])
    pts = np.asarray(whole.points)

    def edges(mask):
        e = np.vstack([tri[mask][:, [0, 1]], tri[mask][:, [1, 2]], tri[mask][:, [2, 0]]])
        return {tuple(sorted(map(int, x))) for x in e}

    shared = sorted(edges(lab == 0) & edges(lab == label))
    if not shared:
        return np.zeros((0, 3))
    return densify(np.array([[pts[a], pts[b]] for a, b in shared]), step)


def ostium_hausdorff(whole, parent_values: np.ndarray, grid_faces: np.ndarray, tubes) -> np.ndarray:
    """Per tube (:func:`vessel_tubes`), the Hausdorff distance (mm) between where it leaves the
    parent on the whole surface (:func:`seam_points`) and the model's ostium, the GSDF zero
    contour loop of ``parent_values`` (x, y, z, gsdf on the grid) nearest its first point; an
    ostium two tubes share is compared with both their seams together (in a bovine arch the
    LCCA leaves the BCA, not the parent: its value is their ostium's). NaN where no tube of an
    ostium meets the parent, or with no contour."""
    out = np.full(len(tubes), np.nan)
    loops = contour_loops(zero_level_set(shape_mesh(parent_values, grid_faces)))
    if not loops:
        return out
    owner = [
        int(np.argmin([np.linalg.norm(c - t.points[0], axis=1).min() for c in loops]))
        for t in tubes
    ]
    seams = [seam_points(whole, 1 + j) for j in range(len(tubes))]
    for j in range(len(tubes)):
        seam = np.vstack([seams[m] for m in range(len(tubes)) if owner[m] == owner[j]])
        if not len(seam):
            continue
        d = np.linalg.norm(seam[:, None] - loops[owner[j]][None], axis=-1)
        out[j] = float(max(d.min(axis=1).max(), d.min(axis=0).max()))
    return out


# --------------------------------------------------------------------------- self-intersection
# --------------------------------------------------------------------------- plausibility
def _ring_list(js: np.ndarray, n_eta: int) -> str:
    js = np.unique(js)
    shown = ", ".join(str(int(j)) for j in js[:8]) + (
        f", ... ({len(js)} rings)" if len(js) > 8 else ""
    )
    lo, hi = js.min() / (n_eta - 1), js.max() / (n_eta - 1)
    where = f"eta {lo:.3f}" if lo == hi else f"eta {lo:.3f}-{hi:.3f}"
    return f"ring{'s' if len(js) > 1 else ''} {shown} ({where})"


def _polygons_self_intersect(uv: np.ndarray) -> np.ndarray:
    """For closed polygons uv (n_rings, n, 2): whether two non-adjacent edges cross properly."""
    n = uv.shape[1]
    i, j = np.triu_indices(n, 2)
    keep = ~((i == 0) & (j == n - 1))
    i, j = i[keep], j[keep]
    a, b = uv[:, i], uv[:, (i + 1) % n]
    c, d = uv[:, j], uv[:, (j + 1) % n]

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return ((o1 * o2 < 0) & (o3 * o4 < 0)).any(axis=1)


def check_plausible(
    mesh, n_xi: int, n_eta: int, *, min_radius: float | None = None, triangle_test: bool = True
) -> list[str]:
    """Problems that make a grid shape implausible (an empty list when there are none).

    Parameters
    ----------
    mesh : pyvista.PolyData
        A shape on the grid (:func:`shape_mesh`), vertices in the grid's eta-major order.
    n_xi, n_eta : int
        The grid size.
    min_radius : float, optional
        A ring point closer than this (mm) to its ring's centroid is a zero radius (default 1 %
        of the median ring radius).
    triangle_test : bool
        Also run the global triangle-triangle test (:func:`self_intersections`).

    Returns
    -------
    list of str
        One sentence per kind of problem, naming the rings (and eta) at fault. The checks are
        listed in the module docstring.
    """
    pts = np.asarray(mesh.points, dtype=np.float64)
    if len(pts) != n_xi * n_eta:
        raise ValueError(f"the mesh has {len(pts)} points, not n_xi * n_eta = {n_xi * n_eta}")
    problems: list[str] = []
    if not np.isfinite(pts).all():
        return ["non-finite coordinates"]
    if "gsdf" in mesh.point_data and not np.isfinite(mesh.point_data["gsdf"]).all():
        problems.append("non-finite GSDF values")

    rings = pts.reshape(n_eta, n_xi, 3)
    centre = rings.mean(axis=1)
    radial = rings - centre[:, None]
    radius = np.linalg.norm(radial, axis=2)
    med = float(np.median(radius))
    lim = 0.01 * med if min_radius is None else float(min_radius)
    bad = np.flatnonzero(radius.min(axis=1) <= lim)
    if len(bad):
        problems.append(
            f"zero radius at {_ring_list(bad, n_eta)}: points within {lim:.3g} mm "
            "of their ring's centroid"
        )

    # best-fit planes, normals oriented along the tube
    _, _, vt = np.linalg.svd(radial, full_matrices=False)
    normal = vt[:, 2]
    axis = np.gradient(centre, axis=0) if n_eta > 1 else normal
    flip = np.einsum("ij,ij->i", normal, axis) < 0
    normal[flip] *= -1
    e1 = vt[:, 0]
    e2 = np.cross(normal, e1)
    uv = np.stack(
        [np.einsum("rkd,rd->rk", radial, e1), np.einsum("rkd,rd->rk", radial, e2)], axis=-1
    )
    area = 0.5 * np.sum(
        uv[:, :, 0] * np.roll(uv[:, :, 1], -1, axis=1)
        - np.roll(uv[:, :, 0], -1, axis=1) * uv[:, :, 1],
        axis=1,
    )
    ref = np.sign(np.median(area)) or 1.0
    bad = np.flatnonzero(np.sign(area) != ref)
    if len(bad):
        problems.append(
            f"inconsistent winding at {_ring_list(bad, n_eta)}: the ring turns the "
            "other way around the tube (or has no area)"
        )
    if n_eta > 1:
        cosang = np.einsum("rkd,rkd->rk", radial[:-1], radial[1:])
        bad = np.flatnonzero((cosang <= 0).any(axis=1))
        if len(bad):
            problems.append(
                f"negative radius between {_ring_list(bad, n_eta)} and the next "
                "ring: the radial direction reverses at some xi (a ring passes "
                "through the axis, or the tube twists)"
            )
    bad = np.flatnonzero(_polygons_self_intersect(uv))
    if len(bad):
        problems.append(f"self-intersection at {_ring_list(bad, n_eta)}: the ring crosses itself")
    if n_eta > 1:
        step = np.einsum("rkd,rd->rk", rings[1:] - rings[:-1], normal[:-1])
        bad = np.flatnonzero((step <= 0).any(axis=1))
        if len(bad):
            problems.append(
                f"self-intersection between {_ring_list(bad, n_eta)} and the next "
                "ring: they cross (the wall folds back along the tube)"
            )
    if triangle_test:
        faces = faces_array(mesh)
        hits = self_intersections(pts, faces)
        if len(hits):
            js = np.unique(faces[hits.ravel()].ravel() // n_xi)
            problems.append(
                f"self-intersection: {len(hits)} pairs of triangles intersect, "
                f"at {_ring_list(js, n_eta)}"
            )
    return problems


def generate_shapes(
    model, weights_sd, n_xi: int, n_eta: int, grid_faces=None, check: bool = True
) -> list[tuple]:
    """New shapes from mode weights, as meshes with their ostium contours and problems.

    Parameters
    ----------
    model : fitted ssm_lib.shape.model.ShapeModel
    weights_sd : array of shape (m, j) or (j,), j <= n_components
        Weights in standard deviations per mode (a warning past 3 sd, see
        :meth:`ShapeModel.generate`).
    n_xi, n_eta : int
        The model's grid.
    grid_faces : int ndarray of shape (n_face, 3), optional
        Default: :func:`ssm_lib.geometry.remesh.grid` ``(n_xi, n_eta).faces``.
    check : bool
        Run :func:`check_plausible` (else the problem lists are empty).

    Returns
    -------
    list of (mesh, contours, problems), one per row of weights
        ``mesh``: PolyData (mm) with point field ``gsdf``; ``contours``: the GSDF zero level set
        as polylines (:func:`zero_level_set`); ``problems``: list of str (empty if plausible).
    """
    from ssm_lib.geometry.remesh import grid

    if grid_faces is None:
        grid_faces = grid(n_xi, n_eta).faces
    w = np.atleast_2d(np.asarray(weights_sd, dtype=np.float64))
    shapes = model.generate(w)
    out = []
    for values in shapes:
        mesh = shape_mesh(values[: model.n_parent_], grid_faces)  # the parent grid's rows
        problems = check_plausible(mesh, n_xi, n_eta) if check else []
        out.append((mesh, zero_level_set(mesh), problems))
    return out
