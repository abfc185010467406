"""Parent-vessel extraction: cut each arch branch off at its ostium, keep the holes, fill them.

The ostium of a branch is where the surface is as near the branch's tube as the parent's: with
``f(p) = |p - c(s*)| - r(s*)`` the distance from a point to a tube (centerline ``c`` with
inscribed radii ``r``, ``s*`` the nearest centerline point), the branch is the part of the surface
where ``f_branch < f_parent``, and the ostium is the curve ``f_parent = f_branch``: the bisector of
the two tubes across the blended junction (the same definition as the synthetic ground truth).
The branch tube is its refined centerline from its end to where it leaves the parent's maximal
inscribed spheres. Cutting along that curve is exact (linear interpolation on the mesh edges), so
the hole boundaries are the ostium loops. Each hole is then filled with a patch of concentric
rings, projected onto the parent tube and smoothed with its boundary fixed, so it continues the
parent wall.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ssm_lib.errors import SampleError
from ssm_lib.geometry.centerline import Centerline, parent_centerline, refine_centerline
from ssm_lib.geometry.ends import arch_branch_names
from ssm_lib.geometry.mesh import boundary_loops, faces_array, keep_component_containing
from ssm_lib.geometry.ostium import OstiumLoop


@dataclass
class Parent:
    """The parent vessel of one aorta: ``with_holes`` (branches cut off at their ostia),
    ``filled`` (the holes patched; its first ``with_holes.n_points`` points are the same),
    ``loops`` (the ostium loops) and the parent ``centerline``."""

    with_holes: object
    filled: object
    loops: list[OstiumLoop]
    centerline: Centerline
    branch_centerlines: dict[str, list[Centerline]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    patch: np.ndarray | None = None  # int8 per filled vertex, 1 inside a hole (None: by index)
    landmarks: Landmarks | None = None  # where it was cut to the cohort's anatomy


class _Tube:
    """Distance to a tube given by a centerline with radii (resampled every 0.5 mm)."""

    def __init__(self, cl: Centerline):
        s = cl.abscissa
        q = np.append(np.arange(0.0, s[-1], 0.5), s[-1])
        self.points = np.column_stack([np.interp(q, s, cl.points[:, k]) for k in range(3)])
        self.radius = np.interp(q, s, cl.radius)
        self.tree = cKDTree(self.points)

    def distance(self, p: np.ndarray) -> np.ndarray:
        d, i = self.tree.query(p)
        return d - self.radius[i]

    def project(self, p: np.ndarray) -> np.ndarray:
        """Points moved radially onto the tube's wall."""
        _, i = self.tree.query(p)
        c = self.points[i]
        v = p - c
        return c + v / np.linalg.norm(v, axis=1)[:, None] * self.radius[i][:, None]


def _branch_centerline(mesh, end, parent: _Tube, cutter=None) -> Centerline:
    """The branch's refined centerline from its end to where it leaves the parent's inscribed
    spheres (the ostium's first approximation). Its radii are capped at 1.2 times the branch's
    own (the median over the outer half): near the parent the inscribed sphere grows into the
    junction's blend and would make the tube swallow the parent wall, and two close ostia
    into one hole."""
    path = np.asarray(end.path, float)
    outside = parent.distance(path) > 0.0  # outside the parent's tube: in the branch
    k = int(np.argmin(outside)) if not outside.all() else len(path)
    cl = refine_centerline(
        mesh, path[: max(k, 3)], start=(end.center, end.normal, end.radius), cutter=cutter
    )
    own = float(np.median(cl.radius[: max(1, len(cl.radius) // 2)]))
    return Centerline(cl.points, np.minimum(cl.radius, 1.2 * own), cl.abscissa)


def _fill_hole(
    points: np.ndarray, loop: np.ndarray, tube: _Tube, n_rings: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A patch over one hole: (new points (k, 3), triangles (t, 3) indexing [points; new])."""
    ring0 = points[loop]
    c = ring0.mean(axis=0)
    radius = np.linalg.norm(ring0 - c, axis=1).mean()
    edge = np.linalg.norm(np.diff(np.vstack([ring0, ring0[:1]]), axis=0), axis=1).mean()
    n_rings = n_rings or max(2, int(np.ceil(radius / max(edge, 1e-6))))
    m = len(loop)
    base = len(points)
    # Inner rings with fewer points as they shrink (resampled by arc length from the scaled
    # loop), so the patch's triangles stay well shaped instead of narrowing into slivers.
    closed = np.vstack([ring0, ring0[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    new, rings, u = [], [np.asarray(loop)], [cum[:-1] / cum[-1]]
    count = base
    for k in range(1, n_rings):
        f = 1.0 - k / n_rings
        mk = max(6, int(round(m * f)))
        t = np.arange(mk) / mk
        ring = np.column_stack([np.interp(t * cum[-1], cum, closed[:, d]) for d in range(3)])
        new.append(c + f * (ring - c))
        rings.append(count + np.arange(mk))
        u.append(t)
        count += mk
    centre_id = count
    tris = []
    for (a, ua), (b, ub) in itertools.pairwise(zip(rings, u, strict=True)):
        i = j = 0  # zip the two rings by their arc-length parameters
        na, nb = len(a), len(b)
        while i < na or j < nb:
            next_a = ua[i + 1] if i + 1 < na else 1.0
            next_b = ub[j + 1] if j + 1 < nb else 1.0
            if i < na and (j >= nb or next_a <= next_b):
                tris.append([a[i % na], a[(i + 1) % na], b[j % nb]])
                i += 1
            else:
                tris.append([a[i % na], b[(j + 1) % nb], b[j % nb]])
                j += 1
    last = rings[-1]
    for j in range(len(last)):
        tris.append([last[j], last[(j + 1) % len(last)], centre_id])
    new_pts = np.vstack(new + [c[None]])
    # Onto the parent wall, then smooth with the hole's boundary fixed, a few times.
    from scipy.sparse import coo_matrix

    allp = np.vstack([points[loop], new_pts])
    local = np.full(base + len(new_pts), -1)
    local[np.asarray(loop)] = np.arange(m)
    local[base:] = m + np.arange(len(new_pts))
    tl = local[np.asarray(tris)]
    e = np.vstack([tl[:, [0, 1]], tl[:, [1, 2]], tl[:, [2, 0]]])
    adj = coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
        shape=(len(allp), len(allp)),
    ).tocsr()
    adj.data[:] = 1.0  # duplicate edges count once
    mean = (adj.multiply(1.0 / np.asarray(adj.sum(axis=1)))).tocsr()
    inner = np.arange(m, len(allp))
    for _ in range(10):
        allp[inner] = tube.project(allp[inner])
        allp[inner] = (mean @ allp)[inner]
    allp[inner] = tube.project(allp[inner])
    return allp[m:], np.asarray(tris)


def _behind_piece(mesh, sp: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Boolean per point: the edge-connected set of points with ``sp <= 0`` nearest ``near``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = faces_array(mesh)
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    behind = sp <= 0
    e = e[behind[e[:, 0]] & behind[e[:, 1]]]
    n = len(sp)
    _, label = connected_components(
        coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False
    )
    cand = np.flatnonzero(behind)
    if len(cand) == 0:
        return behind
    start = cand[np.argmin(np.linalg.norm(np.asarray(mesh.points)[cand] - near, axis=1))]
    return behind & (label == label[start])


def _plane_cut(mesh, origin: np.ndarray, t: np.ndarray, near: np.ndarray):
    """The surface without the piece behind the plane (``origin``, ``t`` pointing to what stays)
    that holds the point nearest ``near``. Only that piece: an infinite plane would also cut
    the descending aorta, which passes beside the root."""
    side = mesh.copy()
    side.point_data.clear()
    sp = (np.asarray(side.points) - origin) @ t
    side.point_data["_s"] = np.where(
        _behind_piece(side, sp, near), sp, np.maximum(np.abs(sp), 1e-9)
    )
    m = side.clip_scalar(scalars="_s", value=0.0, invert=False)
    return m.extract_surface(algorithm="dataset_surface").triangulate().clean(tolerance=0.0)


def _trim_ends(mesh, cl: Centerline, sample: str, margin: float = 0.5):
    """The surface cut by a plane perpendicular to the centerline at each end, ``margin`` mm
    inside the end loop's innermost point, so both ends are clean planar loops (a ragged or
    oblique end, or a flap left by a cap cut, is removed), with the centerline trimmed to the
    planes. Returns (mesh, centerline, [(origin, inward axis)] for the inlet and outlet)."""
    from ssm_lib.geometry.centerline import arc_length

    pts = np.asarray(mesh.points, float)
    loops = boundary_loops(mesh)
    planes, m = [], mesh
    keep = np.ones(len(cl.points), bool)
    for end, inward in ((0, 1.0), (-1, -1.0)):
        c0 = cl.points[end]
        k = 3 if end == 0 else -4
        t = inward * (cl.points[k] - c0) if end == 0 else (cl.points[k] - c0)
        t /= np.linalg.norm(t)
        lp = min(loops, key=lambda lp: np.linalg.norm(lp.center - c0))
        depth = float(((pts[lp.point_ids] - c0) @ t).max()) + margin
        origin = c0 + depth * t
        planes.append((origin, t))
        behind = (cl.points - origin) @ t <= 0  # only the run at this end (not elsewhere)
        run = np.argmin(behind) if end == 0 else np.argmin(behind[::-1])
        if end == 0:
            keep[:run] = False
        else:
            keep[len(keep) - run :] = False
        m = _plane_cut(m, origin, t, lp.center)
    middle = cl.points[len(cl.points) // 2]
    m = keep_component_containing(m, middle)
    m.point_data.clear()
    if keep.sum() < 3:
        raise SampleError(
            sample,
            "the parent centerline is too short after trimming its ends",
            "check the inlet and outlet found by the cohort stage",
        )
    p = np.vstack([planes[0][0], cl.points[keep], planes[1][0]])
    r = np.concatenate([[cl.radius[keep][0]], cl.radius[keep], [cl.radius[keep][-1]]])
    return m, Centerline(p, r, arc_length(p)), planes


#: the anatomical landmarks of a parent, in order along its centerline (see :class:`Landmarks`)
LANDMARKS = ("proximal_cut", "first_ostium", "last_ostium", "distal_cut")


@dataclass
class Landmarks:
    """Where a parent was cut to the same anatomy as the rest of the cohort.

    ``abscissa`` (mm) of each of :data:`LANDMARKS` along the parent centerline before the cut,
    from its root end: the first and last ostia (the projections of the first and last ostium
    loops' centres onto the centerline), and the proximal and distal cuts (``proximal_mm``
    upstream of the first ostium, ``distal_mm`` downstream of the last; NaN where that end was
    kept whole). ``points`` (4, 3) are the same places on the centerline; ``length_mm`` the
    centerline's length before the cuts."""

    abscissa: np.ndarray
    points: np.ndarray
    length_mm: float


def _ostium_abscissae(cl: Centerline, cut, holes) -> np.ndarray:
    """Abscissa (mm) on ``cl`` of each hole loop's centre, in the holes' order."""
    pts = np.asarray(cut.points)
    centres = np.array([pts[lp.point_ids].mean(axis=0) for lp in holes])
    _, at = cKDTree(cl.points).query(centres)
    return cl.abscissa[at]


def _at_abscissa(cl: Centerline, s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The point, unit tangent (towards larger abscissa) and radius of ``cl`` at abscissa ``s``.
    The tangent is the chord over one local radius (at least 5 mm) either side: a centerline
    wanders by a few mm in a wide root, and a cut perpendicular to a 2 mm chord there would
    run obliquely through the wall."""
    a = cl.abscissa
    r = float(np.interp(s, a, cl.radius))

    def point(q):
        return np.array([np.interp(q, a, cl.points[:, k]) for k in range(3)])

    w = max(5.0, r)
    t = point(min(s + w, a[-1])) - point(max(s - w, 0.0))
    return point(s), t / np.linalg.norm(t), r


def _cut_to_anatomy(mesh, cl: Centerline, planes, s_lo, s_hi, s_ostia, sample: str):
    """The trimmed parent wall cut again by a plane perpendicular to its centerline at abscissa
    ``s_lo`` (proximal) and at ``s_hi`` (distal); ``None`` keeps that end.

    A plane that would cross the end it replaces (a root whose centerline bends fast, so the
    planes meet inside the vessel) moves away from that end, 1 mm at a time, until it does not,
    but no nearer than 10 mm to the ostia (``s_ostia``: the first and last); the move is noted.
    Returns (mesh, centerline from the new proximal end, planes like :func:`_trim_ends`, the
    abscissae used (None: kept), notes)."""
    from ssm_lib.geometry.centerline import arc_length

    planes = list(planes)
    pts = np.asarray(mesh.points)
    loops = boundary_loops(mesh)
    end_pts = []
    for o, t in planes:  # the end loops: the boundary loops that lie in the trim planes
        lp = min(loops, key=lambda lp: np.abs((pts[lp.point_ids] - o) @ t).max())
        end_pts.append(pts[lp.point_ids])
    keep = np.ones(len(cl.points), bool)
    ends, used, notes = [None, None], [None, None], []
    m = mesh
    for k, (s, sign) in enumerate(((s_lo, 1.0), (s_hi, -1.0))):
        if s is None:
            continue
        name = ("proximal", "distal")[k]
        stop = s_ostia[0] - 10.0 if k == 0 else s_ostia[1] + 10.0
        q = float(s)
        while True:
            origin, t, r = _at_abscissa(cl, q)
            t = sign * t  # pointing into what stays
            if ((end_pts[k] - origin) @ t).max() < -0.5:
                break
            q += sign
            if sign * (stop - q) < 0:
                q = None
                break
        if q is None:
            notes.append(f"no {name} cut near {s:.0f} mm crosses the wall cleanly: end kept whole")
            continue
        if abs(q - s) > 1e-9:
            notes.append(
                f"the {name} cut moved from {s:.0f} to {q:.0f} mm along the centerline, where "
                "its plane no longer crosses the end it replaces"
            )
        m = _plane_cut(m, origin, t, planes[k][0])  # the old end's centre lies in what goes
        planes[k] = (origin, t)
        ends[k], used[k] = (origin, r), q
        keep &= (cl.abscissa > q) if k == 0 else (cl.abscissa < q)
    if keep.sum() < 3:
        raise SampleError(
            sample,
            "the parent centerline is too short between its anatomical cuts",
            "lower the parent stage's proximal_mm or distal_mm",
        )
    m = keep_component_containing(m, cl.points[keep][len(cl.points[keep]) // 2])
    m.point_data.clear()
    p, r = cl.points[keep], cl.radius[keep]
    if ends[0] is not None:
        p, r = np.vstack([ends[0][0], p]), np.r_[ends[0][1], r]
    if ends[1] is not None:
        p, r = np.vstack([p, ends[1][0]]), np.r_[r, ends[1][1]]
    return m, Centerline(p, r, arc_length(p)), planes, used, notes


def _clip_branches(mesh, ptube: _Tube, tubes: dict, planes, aorta, names, sample: str):
    """The wall with every branch clipped off at its ostium (the bisector of the parent's and
    the branch's tubes), and the holes that leaves (the end loops and "other" ends excluded)."""
    pts = np.asarray(mesh.points, float)
    f_parent = ptube.distance(pts)
    f_branch = np.full(len(pts), np.inf)
    for name in names:
        for tube in tubes[name]:
            f_branch = np.minimum(f_branch, tube.distance(pts))
    m = mesh.copy()
    m.point_data["_h"] = f_parent - f_branch  # > 0 on the branches
    cut = m.clip_scalar(scalars="_h", value=0.0, invert=True)
    cut = cut.extract_surface(algorithm="dataset_surface").triangulate().clean(tolerance=0.0)
    cut = keep_component_containing(cut, planes[0][0])
    cut.point_data.clear()
    loops = boundary_loops(cut)
    cpts = np.asarray(cut.points)
    others = [e.center for e in aorta.ends if e.role == "other"]
    holes = [
        lp
        for lp in loops
        if not any(np.abs((cpts[lp.point_ids] - o) @ t).max() < 1e-3 for o, t in planes)
        and all(np.linalg.norm(lp.center - c) > 1.0 for c in others)
    ]
    if not holes:
        raise SampleError(
            sample,
            f"cutting the {len(names)} arch branches left no hole",
            "check the branch ends found by the cohort stage",
        )
    return cut, holes


def extract_parent(
    aorta, sample: str = "", proximal_mm: float = 0.0, distal_mm: float = 0.0
) -> Parent:
    """Cut the arch branches of an opened aorta (:class:`ssm_lib.geometry.ends.OpenedAorta`) off at their
    ostia and fill the holes. Raises :class:`SampleError` when a branch cannot be cut cleanly.

    ``proximal_mm`` and ``distal_mm`` (0: keep that end whole) cut the parent to the same
    anatomy in every sample: perpendicular to its centerline ``proximal_mm`` upstream of the
    first ostium and ``distal_mm`` downstream of the last; the landmarks are in
    ``Parent.landmarks``. A sample that does not reach that far keeps its end, with a note."""
    from ssm_lib.geometry.sections import SectionCutter

    cutter = SectionCutter(aorta.mesh)  # one for every centerline refined on this mesh
    mesh, pcl, planes = _trim_ends(aorta.mesh, parent_centerline(aorta, cutter), sample)
    ptube = _Tube(pcl)
    groups: dict[str, list] = {}
    for e in aorta.ends:
        if e.role == "branch":
            groups.setdefault(e.branch, []).append(e)
    if not groups:
        raise SampleError(
            sample, "no arch branches to cut off", "check the cohort stage found the head vessels"
        )
    bcls: dict[str, list[Centerline]] = {}
    names = list(groups)
    tubes: dict[str, list[_Tube]] = {}
    for name in names:
        for e in groups[name]:
            cl = _branch_centerline(aorta.mesh, e, ptube, cutter)
            bcls.setdefault(name, []).append(cl)
            tubes.setdefault(name, []).append(_Tube(cl))
    cut, holes = _clip_branches(mesh, ptube, tubes, planes, aorta, names, sample)
    notes = []
    s_ost = _ostium_abscissae(pcl, cut, holes)
    ostia = (float(s_ost.min()), float(s_ost.max()))
    length = float(pcl.abscissa[-1])
    s_lo = ostia[0] - proximal_mm if proximal_mm > 0 else None
    s_hi = ostia[1] + distal_mm if distal_mm > 0 else None
    if s_lo is not None and s_lo < 1.0:
        notes.append(
            f"the root reaches {ostia[0]:.0f} mm upstream of the first ostium, not "
            f"{proximal_mm:.0f} mm: kept whole"
        )
        s_lo = None
    if s_hi is not None and s_hi > length - 1.0:
        notes.append(
            f"the descending aorta reaches {length - ostia[1]:.0f} mm beyond the last ostium, "
            f"not {distal_mm:.0f} mm: kept whole"
        )
        s_hi = None
    cut_cl = pcl
    if s_lo is not None or s_hi is not None:
        n_holes = len(holes)
        mesh, cut_cl, planes, (s_lo, s_hi), moved = _cut_to_anatomy(
            mesh, pcl, planes, s_lo, s_hi, ostia, sample
        )
        notes += moved
        ptube = _Tube(cut_cl)
        cut, holes = _clip_branches(mesh, ptube, tubes, planes, aorta, names, sample)
        if len(holes) != n_holes:
            raise SampleError(
                sample,
                f"the anatomical cuts changed the ostia ({n_holes} holes, then {len(holes)})",
                "raise the parent stage's proximal_mm or distal_mm",
            )
    at = np.array([np.nan if v is None else v for v in (s_lo, ostia[0], ostia[1], s_hi)])
    landmarks = Landmarks(
        at,
        np.array([_at_abscissa(pcl, a)[0] if np.isfinite(a) else np.full(3, np.nan) for a in at]),
        length,
    )
    pcl = cut_cl
    cpts = np.asarray(cut.points)
    if len(holes) > len(names):
        # The cohort stage took separate branches for one (e.g. two stubs read as a trunk): the
        # holes say how many ostia there are; name them in order along the parent centerline.
        _, at = cKDTree(pcl.points).query(np.array([lp.center for lp in holes]))
        holes = [holes[k] for k in np.argsort(pcl.abscissa[at], kind="stable")]
        renamed = arch_branch_names(len(holes))
        notes.append(
            f"{len(holes)} ostia for the {len(names)} arch branches of the cohort "
            f"stage ({', '.join(names)}): named {', '.join(renamed)} along the arch"
        )
        # each vessel end (not the cohort stage's group of ends, which one hole would then
        # share with another) goes to the hole whose loop lies nearest its tube; a hole no end
        # comes through (the cohort stage found no end for it) gets no centerline
        ends = [(cl, t) for n in names for cl, t in zip(bcls[n], tubes[n], strict=True)]
        hole_of = [
            int(np.argmin([np.median(np.abs(t.distance(cpts[lp.point_ids]))) for lp in holes]))
            for _, t in ends
        ]
        bcls = {
            new: [cl for (cl, _), h2 in zip(ends, hole_of, strict=True) if h2 == h]
            for h, new in enumerate(renamed)
            if h in hole_of
        }
        order = [OstiumLoop(sample, n, lp.point_ids) for n, lp in zip(renamed, holes, strict=True)]
        return Parent(cut, _filled(cut, order, ptube), order, pcl, bcls, notes, landmarks=landmarks)
    # Each branch goes to the hole whose loop lies on its tube. Two branches in one hole share
    # an ostium (a bovine arch, or ostia so close that no parent wall is left between them).
    # Every hole gets one branch first (the assignment with the least total distance: two
    # branches whose tubes both come near one loop must not leave another hole without one),
    # then any branch left over joins the hole nearest its tube.
    from scipy.optimize import linear_sum_assignment

    cpts_all = np.asarray(cut.points, float)
    cost = np.array(
        [
            [
                np.median(
                    np.min(
                        [np.abs(t.distance(cpts_all[lp.point_ids])) for t in tubes[name]], axis=0
                    )
                )
                for lp in holes
            ]
            for name in names
        ]
    )  # (branch, hole) mm
    members: list[list[str]] = [[] for _ in holes]
    rows, cols = linear_sum_assignment(cost)
    for r, c in zip(rows, cols, strict=True):
        members[c].append(names[r])
    for r, name in enumerate(names):
        if r not in rows:
            members[int(np.argmin(cost[r]))].append(name)
    members = [sorted(m, key=names.index) for m in members]
    if not all(members):
        raise SampleError(
            sample,
            "a hole matches no arch branch",
            "check the branch ends found by the cohort stage",
        )
    named = [
        (names.index(m[0]), OstiumLoop(sample, "+".join(m), lp.point_ids))
        for m, lp in zip(members, holes, strict=True)
    ]
    notes += [f"the {' and '.join(m)} ostia touch: one hole" for m in members if len(m) > 1]
    order = [lp for _, lp in sorted(named, key=lambda t: t[0])]
    return Parent(cut, _filled(cut, order, ptube), order, pcl, bcls, notes, landmarks=landmarks)


def _filled(cut, loops: list[OstiumLoop], tube: _Tube):
    """The parent with every hole patched (its first points are those of ``cut``)."""
    import pyvista as pv

    fpts = np.asarray(cut.points, float)
    faces = [faces_array(cut)]
    directed = {
        (int(a), int(b)) for f in faces[0] for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    }
    for lp in loops:  # each patch's new points are numbered after all the points so far
        new, tris = _fill_hole(fpts, lp.vertices, tube)
        # The patch must run each loop edge against the wall's direction (one orientation).
        if (int(lp.vertices[0]), int(lp.vertices[1])) in directed:
            tris = tris[:, ::-1]
        fpts = np.vstack([fpts, new])
        faces.append(tris)
    f = np.vstack(faces)
    return pv.PolyData(fpts, np.column_stack([np.full(len(f), 3), f]).ravel())


def with_vmtk_paths(aorta, sample: str = ""):
    """The opened aorta with its medial paths replaced by VMTK centerlines (run in a child
    process: a VMTK crash fails this sample only)."""
    import dataclasses

    from ssm_lib.geometry.vmtk_route import run_isolated, vmtk_centerlines

    inlet = next(e for e in aorta.ends if e.role == "inlet")
    targets = [e for e in aorta.ends if e.role != "inlet"]
    lines, _, _ = run_isolated(
        vmtk_centerlines,
        aorta.mesh,
        inlet.center,
        [e.center for e in targets],
        sample,
        sample=sample,
    )
    paths = {id(e): ln for e, ln in zip(targets, lines, strict=True)}
    ends = [
        dataclasses.replace(e, path=paths[id(e)][::-1]) if id(e) in paths else e for e in aorta.ends
    ]
    main = next(ln for e, ln in zip(targets, lines, strict=True) if e.role == "outlet")
    return dataclasses.replace(
        aorta, ends=ends, main_path=main, notes=[*aorta.notes, "centerlines from VMTK"]
    )


#: a user's parent vertex farther than this from their parent-with-holes is inside a hole (mm)
PATCH_TOLERANCE_MM = 0.05


def user_parent(
    sample: str, filled, with_holes, centerline: Centerline, branches: list[str]
) -> Parent:
    """A parent given by the user (the thesis's manual route): check it and record it.

    ``filled`` must be a cylinder (two open ends), ``with_holes`` the same wall with one hole
    per ostium; the holes are named in order along the centerline (``branches`` are the cohort
    stage's names, used when the counts agree)."""
    from ssm_lib.geometry.mesh import validate_surface

    filled = validate_surface(filled, sample, min_points=100)
    with_holes = validate_surface(with_holes, sample, min_points=100)
    ends = [lp for lp in boundary_loops(filled)]
    if len(ends) != 2:
        raise SampleError(
            sample,
            f"the user's parent has {len(ends)} open boundaries, not 2",
            "give a parent with its ostia filled and both ends open",
        )
    loops = boundary_loops(with_holes)
    holes = [lp for lp in loops if min(np.linalg.norm(lp.center - e.center) for e in ends) > 1.0]
    if not holes:
        raise SampleError(
            sample,
            "the user's parent with holes has no hole",
            "give the parent with the branch ostia cut out",
        )
    _, at = cKDTree(centerline.points).query(np.array([lp.center for lp in holes]))
    holes = [holes[k] for k in np.argsort(centerline.abscissa[at], kind="stable")]
    names = list(branches) if len(branches) == len(holes) else arch_branch_names(len(holes))
    d, _ = cKDTree(np.asarray(with_holes.points)).query(np.asarray(filled.points))
    far = np.asarray(filled.points)[d > 5.0]
    if len(far) > 0.2 * filled.n_points:
        raise SampleError(
            sample,
            "the user's parent and parent with holes do not overlap",
            "give the two meshes of the same vessel, in the same frame",
        )
    return Parent(
        with_holes,
        filled,
        [OstiumLoop(sample, n, lp.point_ids) for n, lp in zip(names, holes, strict=True)],
        centerline,
        {},
        [f"user-given parent with {len(holes)} holes"],
        patch=(d > PATCH_TOLERANCE_MM).astype(np.int8),
    )


def patch_field(parent: Parent) -> np.ndarray:
    """int8 per vertex of the filled parent: 1 where it patches a hole, 0 on the wall."""
    if parent.patch is not None:
        return parent.patch
    patch = np.zeros(parent.filled.n_points, np.int8)
    patch[parent.with_holes.n_points :] = 1
    return patch


def without_ears(par: Parent) -> Parent:
    """The parent with its boundary ears split (see :func:`ssm_lib.geometry.mesh.split_boundary_ears`),
    the patch flags carried over (the new points lie on the wall)."""
    import dataclasses

    from ssm_lib.geometry.mesh import split_boundary_ears

    filled = par.filled.copy()
    filled.point_data["patch"] = patch_field(par)
    filled = split_boundary_ears(filled)
    patch = np.asarray(filled.point_data.pop("patch"), dtype=np.int8)
    return dataclasses.replace(par, filled=filled, patch=patch)
