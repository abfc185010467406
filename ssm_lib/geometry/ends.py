"""Vessel ends of an aorta surface: find them, open capped ones, name them, crop to the thorax.

Works on open meshes (the ends are the boundary loops) and on closed ones (the ends are found from
the interior skeleton, :mod:`ssm_lib.geometry.skeleton`, and each cap is cut off perpendicular to the vessel
where the vessel reaches its full radius). Roles: the ``inlet`` at the aortic root, the ``outlet``
of the descending aorta, the arch ``branch`` ends named BCA, LCCA, LSA in order along the arch from
the root (a trunk that divides again, as the brachiocephalic trunk does, is one branch whose ends
are ``BCA_1``, ``BCA_2``), and ``other`` ends that join the descending aorta. A whole-aorta mesh is
cut to its thoracic part: above the first abdominal branch, or at a given length along the
centerline from the root.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ssm_lib.errors import SampleError
from ssm_lib.geometry.centerline import arc_length
from ssm_lib.geometry.mesh import boundary_loops, keep_component_containing
from ssm_lib.geometry.sections import cross_section
from ssm_lib.geometry.skeleton import VoxelSkeleton, build_skeleton, find_ends

ARCH_NAMES = ("BCA", "LCCA", "LSA")


@dataclass
class VesselEnd:
    """One open end of the vessel tree (mm).

    ``center``/``normal``/``radius`` are those of its boundary loop, ``normal`` pointing out of the
    vessel; ``branch`` is the arch branch it belongs to (``None`` for inlet and outlet);
    ``junction_mm`` the abscissa along the main centerline, from the root, where its path joins it;
    ``opened`` says whether the loop was there (``"loop"``), a cap was cut off (``"cut"``) or the
    mesh was cropped there (``"crop"``).
    """

    name: str
    role: str
    center: np.ndarray
    normal: np.ndarray
    radius: float
    branch: str | None = None
    junction_mm: float = 0.0
    opened: str = "loop"
    path: np.ndarray | None = field(default=None, repr=False)  # medial path, tip to root (mm)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "role": self.role,
            "branch": self.branch,
            "center": [round(float(v), 4) for v in self.center],
            "normal": [round(float(v), 6) for v in self.normal],
            "radius": round(float(self.radius), 4),
            "junction_mm": round(self.junction_mm, 3),
            "opened": self.opened,
        }


@dataclass
class OpenedAorta:
    """An aorta surface with every end open and named, and the main centerline it was found on."""

    mesh: object
    ends: list[VesselEnd]
    superior: np.ndarray
    main_path: np.ndarray
    cropped_at_mm: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def branches(self) -> list[str]:
        """Arch branch names in order along the arch."""
        seen = []
        for e in sorted(self.ends, key=lambda e: e.junction_mm):
            if e.branch and e.branch not in seen:
                seen.append(e.branch)
        return seen


def arch_branch_names(n: int) -> list[str]:
    """Names of ``n`` arch branches in order from the root: BCA, LCCA, LSA; with two, BCA and
    LSA (the commonest variant, a bovine arch, has BCA and LCCA share an ostium); a fourth and
    further ones between LCCA and LSA are ARCH3, ARCH4, ..."""
    if n <= 0:
        return []
    if n == 1:
        return ["BCA"]
    if n == 2:
        return ["BCA", "LSA"]
    return ["BCA", "LCCA"] + [f"ARCH{k + 3}" for k in range(n - 3)] + ["LSA"]


def _cut_end(mesh, origin, normal, tip, keep_point):
    """Cut off the end of a vessel at the plane (``origin``, ``normal`` pointing out of it).

    Removed: the part of the surface beyond the plane that is connected, beyond the plane, to the
    surface point nearest ``tip``; the rest of the surface, even where it crosses the plane
    elsewhere, is kept. The cut is exact on the plane. Returns the component nearest
    ``keep_point``.
    """
    from ssm_lib.geometry.mesh import pieces_beyond

    p = np.asarray(mesh.points, dtype=float)
    h = (p - origin) @ normal
    beyond = h > 0
    lab = pieces_beyond(mesh, h)
    cand = np.nonzero(beyond)[0]
    if len(cand) == 0:
        raise ValueError("the cut plane does not cross the surface")
    start = cand[np.argmin(np.linalg.norm(p[cand] - tip, axis=1))]
    region = beyond & (lab == lab[start])
    g = np.where(region | ~beyond, -h, 1.0)
    m = mesh.copy()
    m.point_data["_g"] = g
    out = m.clip_scalar(scalars="_g", value=0.0, invert=False)
    out = out.extract_surface(algorithm="dataset_surface").triangulate().clean(tolerance=0.0)
    out = keep_component_containing(out, keep_point)
    out.point_data.pop("_g", None)
    return out, float(np.linalg.norm(p[region] - origin, axis=1).max())


def _cap_plane(mesh, path: np.ndarray, tip: np.ndarray, radius: float, limit: float):
    """Where to cut a capped end: (origin, outward normal, depth from the tip in mm).

    The axis is first taken from the medial path past the cap's influence (arc ``radius`` to
    ``2 radius``), then refined from the centroids of two cross-sections of the surface (a voxel
    path wanders in a wide vessel; section centroids lie on the axis). Planes perpendicular to
    it are moved in from the tip 1 mm at a time until the cross-section stops growing, and the
    cut is 1 mm further in.
    """
    arc = arc_length(path)
    a0, a1 = radius + 2.0, 2.0 * radius + 6.0
    if arc[-1] < a1:
        a0, a1 = 0.3 * arc[-1], arc[-1]
    seg = path[(arc >= a0) & (arc <= a1)]
    if len(seg) < 3:
        raise ValueError("too short to find its axis")
    c = seg.mean(axis=0)
    _, _, vt = np.linalg.svd(seg - c, full_matrices=False)
    n = vt[0] if vt[0] @ (tip - c) > 0 else -vt[0]
    t_tip = float(n @ (tip - c))
    near, far = min(radius + 2.0, 0.5 * limit), min(2.0 * radius + 6.0, limit)
    for _ in range(2):
        if far - near < 3.0:
            break
        (r1, c1, _), (r2, c2, _) = (
            cross_section(mesh, c + (t_tip - d) * n, n) for d in (near, far)
        )
        if r1 <= 0 or r2 <= 0 or np.linalg.norm(c1 - c2) < 1.0:
            break
        n_new = (c1 - c2) / np.linalg.norm(c1 - c2)
        if n_new @ n < np.cos(np.radians(45)):
            break
        n, c = n_new, c2
        t_tip = float(n @ (tip - c))
    depths = np.arange(1.0, max(2.0, min(limit, radius + 4.0)) + 0.5, 1.0)
    rho = np.array([cross_section(mesh, c + (t_tip - d) * n, n).radius for d in depths])
    if rho.max() <= 0:
        raise ValueError("no cross-section found near it")
    # The cap's rounding ends where the section stops growing fast: within 3 % of the next 3 mm.
    # (Not "95 % of the largest": the vessel may widen further in, e.g. at an aneurysm.)
    ahead = np.array([rho[k : k + 4].max() for k in range(len(rho))])
    full = np.nonzero((rho >= 0.97 * ahead) & (rho > 0))[0]
    depth = min(float(depths[full[0]] if len(full) else depths[-1]) + 1.0, limit)
    return c + (t_tip - depth) * n, n, depth


def _open_cap(mesh, path, tip, radius, limit, keep_point):
    """Cut one capped end off ``mesh`` (see :func:`_cap_plane`, :func:`_cut_end`), checked: the
    cut removes only the cap and makes exactly one new opening. Raises ValueError otherwise."""
    origin, n, depth = _cap_plane(mesh, path, tip, radius, limit)
    before = len(boundary_loops(mesh))
    out, reach = _cut_end(mesh, origin, n, tip, keep_point)
    if reach > 3.0 * (radius + depth) + 5.0:
        raise ValueError(f"the cut would remove surface up to {reach:.0f} mm away")
    made = len(boundary_loops(out)) - before
    if made != 1:
        raise ValueError(f"the cut made {made} new openings instead of one")
    return out


class _Tree:
    """Paths of a skeleton's medial shortest-path tree rooted at one voxel."""

    def __init__(self, sk: VoxelSkeleton, root: int):
        self.sk, self.root, self.pred = sk, root, sk.medial_tree(root)

    def path(self, voxel: int) -> np.ndarray:
        return self.sk.path(self.pred, voxel)


def _end_radius(sk: VoxelSkeleton, path: np.ndarray, branch_length: float) -> float:
    """Vessel radius near an end: upper quartile of the wall distance along its first stretch."""
    arc = arc_length(sk.coords[path])
    span = min(30.0, 0.6 * branch_length) if np.isfinite(branch_length) else 30.0
    seg = sk.radius[path[arc <= max(span, 3 * sk.spacing)]]
    return float(np.percentile(seg, 75))


#: a vessel's length along its main axis over the cube root of its volume: a sphere 1.2, a cube
#: at most 1.7, a tube 100 mm long and 10 mm in radius 3.2; the real aortas here 4.3 to 10.6 and
#: the synthetic ones about 4.6
MIN_ELONGATION = 2.0


def elongation(surface) -> float:
    """Extent of a closed surface along its principal axis (of its vertices) over the cube root
    of its enclosed volume; scale-free, frame-free."""
    pts = np.asarray(surface.points, float)
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.svd(centred.T @ centred)[0][:, 0]
    extent = float(np.ptp(centred @ axis))
    volume = abs(float(surface.volume))
    return extent / volume ** (1.0 / 3.0) if volume > 0 else float("inf")


class _MainPath(NamedTuple):
    """The skeleton's path from the root to the distal end, with what the phases read off it."""

    tree: _Tree  # shortest-path tree of the skeleton rooted at the root's tip
    ids: np.ndarray  # skeleton voxels, root -> distal
    points: np.ndarray  # (n, 3) mm
    radius: np.ndarray  # (n,) inscribed radius, mm
    s: np.ndarray  # (n,) arc length from the root, mm
    height: np.ndarray  # (n,) along the superior direction, mm
    apex: int  # index of the arch's top
    s_down: float  # where the descending aorta passes below the root's height, mm


class _Junctions(NamedTuple):
    """Where each end other than the root and the distal end joins the main path."""

    info: dict  # end index -> junction abscissa (mm) along the main path, for ends to open
    trunk_probe: dict  # end index -> (point, radius) on its path just outside the main lumen
    ignored: dict  # thin ends (not opened) -> junction abscissa: they still mark the abdomen
    arch: list  # the arch branches' ends, in order along the arch
    distal: list  # the other ends (coronary stubs, intercostal, abdominal branches)


def _skeleton_and_tips(surface, closed, sample, spacing, require_branches, ov):
    """Phase 1: the interior skeleton and its tips, refusing early where the evidence is cheap."""
    # A blob (a sphere, a lump) is refused before the voxel skeleton, whose cost grows with the
    # enclosed volume.
    ratio = elongation(closed)
    if ratio < MIN_ELONGATION:
        raise SampleError(
            sample,
            f"the surface is not shaped like a vessel: its length "
            f"along its main axis is {ratio:.1f} times the cube root of its volume "
            f"(at least {MIN_ELONGATION:g} for a vessel; about 5 for a thoracic "
            "aorta)",
            "give the aorta's surface (a tube with its branches)",
        )
    try:
        sk = find_ends(build_skeleton(closed, spacing))
    except ValueError as exc:
        raise SampleError(
            sample,
            f"no vessel interior found ({exc})",
            "check the mesh is a closed or open vessel surface in mm",
        ) from exc
    tips = list(sk.ends)
    if len(tips) < 2:
        raise SampleError(
            sample,
            f"found {len(tips)} vessel end(s); an aorta has at least an inlet and an outlet",
            "name the ends in a sidecar <sample>.json",
        )
    if require_branches and len(tips) < 3 and not ov.get("branches"):
        # Inlet and outlet only: no arch branch can be found, so the caps are not cut first.
        raise SampleError(
            sample,
            f"no arch branches found ({len(tips)} vessel ends in "
            "all: an inlet and an outlet only): this pipeline models the aorta "
            "with its head vessels",
            "check the mesh includes the arch branches",
        )
    return sk, tips


def _root_and_distal(sk, tips, radii, ov, sample, notes):
    """Phase 2: which tips are the root and the distal end, and the superior direction."""
    # The main path joins the root to the descending aorta: of the two widest ends, the one whose
    # farthest end (inside the vessel) is the other. A whole aorta has one wide end (the root);
    # its main path runs to the end farthest from it (an iliac or femoral artery).
    by_r = [int(i) for i in np.argsort(radii)[::-1]]
    far = {}
    for i in by_r[:2]:
        d = sk.euclidean_distance(tips[i])
        far[i] = int(np.argmax([d[t] for t in tips]))
    a_, b_ = by_r[0], by_r[1]
    pair = (a_, b_) if far[a_] == b_ or far[b_] == a_ else (a_, far[a_])
    main = sk.coords[_Tree(sk, tips[pair[0]]).path(tips[pair[1]])]

    if "superior" in ov:
        up = np.asarray(ov["superior"], float)
        up /= np.linalg.norm(up)
    else:
        z = main[:, 2]
        k = max(1, len(z) // 10)
        inner = z[k:-k] if len(z) > 2 * k else z
        if inner.max() > max(z[0], z[-1]) + 10.0:
            up = np.array([0.0, 0.0, 1.0])
        elif inner.min() < min(z[0], z[-1]) - 10.0:
            up = np.array([0.0, 0.0, -1.0])
            notes.append(
                "the arch is the lowest part of the main path: +z is inferior in this "
                "frame, so superior was taken as -z"
            )
        else:
            up = np.array([0.0, 0.0, 1.0])
            notes.append("no arch found above both main ends; superior taken as +z")

    i_root, i_dist = pair
    if sk.coords[tips[i_dist]] @ up > sk.coords[tips[i_root]] @ up:
        i_root, i_dist = i_dist, i_root
    if "inlet" in ov:
        i_root = _nearest_tip(sk, tips, ov["inlet"])
    if "outlet" in ov:
        i_dist = _nearest_tip(sk, tips, ov["outlet"])
    if i_root == i_dist:
        raise SampleError(
            sample,
            "the inlet and the outlet are the same end",
            "check the inlet/outlet points in the sidecar",
        )
    return i_root, i_dist, up


def _nearest_tip(sk, tips, point) -> int:
    return int(np.argmin([np.linalg.norm(sk.coords[t] - np.asarray(point, float)) for t in tips]))


def _main_path(sk, tips, i_root, i_dist, up) -> _MainPath:
    """Phase 3: the main path from the root to the distal end, its heights and the arch."""
    tree = _Tree(sk, tips[i_root])
    ids = tree.path(tips[i_dist])[::-1]  # root -> distal
    points = sk.coords[ids]
    s = arc_length(points)
    height = points @ up
    apex = int(np.argmax(height))
    below = np.nonzero(height[apex:] < height[0])[0]
    s_down = s[apex + below[0]] if len(below) else s[-1]
    return _MainPath(tree, ids, points, sk.radius[ids], s, height, apex, s_down)


def _junctions(sk, tips, radii, i_root, i_dist, m: _MainPath, min_end_radius, up) -> _Junctions:
    """Phase 4: where every other end joins the main path, and which ends are arch branches."""
    main_tree = cKDTree(m.points)
    info, trunk_probe, ignored = {}, {}, {}
    for i, t in enumerate(tips):
        if i in (i_root, i_dist):
            continue
        p = sk.coords[m.tree.path(t)]
        dist, near = main_tree.query(p)
        inside = np.nonzero(dist < m.radius[near])[0]
        s_j = float(m.s[near[inside[0] if len(inside) else -1]])
        if radii[i] < min_end_radius:
            ignored[i] = s_j
            continue
        info[i] = s_j
        # Where the path runs 8 mm before it enters the main lumen: inside a shared trunk if any.
        e = inside[0] if len(inside) else len(p) - 1
        arc_p = arc_length(p)
        k_out = int(np.searchsorted(arc_p, max(arc_p[e] - 8.0, 0.0)))
        trunk_probe[i] = (p[k_out], float(sk.radius[m.tree.path(t)][k_out]))
    # Arch branches join the upper half of the arch and run upwards from there; the rest (e.g.
    # coronary stubs at the root, intercostal or abdominal branches) are "other" ends.
    h_root, h_apex = m.height[0], m.height[m.apex]
    arch = []
    for i, s_j in info.items():
        k = min(int(np.searchsorted(m.s, s_j)), len(m.points) - 1)
        if (
            s_j < m.s_down
            and m.height[k] >= h_root + 0.5 * (h_apex - h_root)
            and sk.coords[tips[i]] @ up > m.height[k]
        ):
            arch.append(i)
    arch.sort(key=lambda i: info[i])
    distal = [i for i in info if i not in arch]
    return _Junctions(info, trunk_probe, ignored, arch, distal)


def _distal_cut(
    cut,
    j: _Junctions,
    m: _MainPath,
    radii,
    i_dist,
    abdominal_margin_mm,
    thoracic_descending_mm,
    sample,
    notes,
):
    """Phase 5: where a whole aorta is cropped to its thoracic part (mm along the main path, or
    None), and the distal ends that stay."""
    cut_s = None
    if cut == "auto":
        abdominal = [
            s_j
            for i, s_j in list(j.info.items()) + list(j.ignored.items())
            if s_j > m.s_down and i not in j.arch
        ]
        if abdominal:
            cut_s = min(abdominal) - abdominal_margin_mm
        k_down = min(int(np.searchsorted(m.s, m.s_down)), len(m.points) - 1)
        if cut_s is None and radii[i_dist] < 0.5 * m.radius[k_down]:
            # No abdominal branch was segmented, but the main path narrows to an iliac or
            # femoral artery: keep a typical thoracic descending aorta below the arch.
            cut_s = m.s_down + thoracic_descending_mm
            notes.append(
                f"no abdominal branch found; the main path narrows distally, so it was "
                f"cut {thoracic_descending_mm:.0f} mm below the arch"
            )
    elif cut is not None:
        cut_s = float(cut)
    if cut_s is not None and cut_s >= m.s[-1] - 5.0:
        cut_s = None
    distal = j.distal
    if cut_s is not None:
        last_arch = max([j.info[i] for i in j.arch], default=m.s[m.apex])
        if cut_s < last_arch + 30.0:
            raise SampleError(
                sample,
                f"the distal cut at {cut_s:.0f} mm along the "
                f"centerline is within 30 mm of the last arch branch "
                f"({last_arch:.0f} mm)",
                "give distal_cut_mm further down",
            )
        distal = [i for i in distal if j.info[i] < cut_s]
    return cut_s, distal


def _arch_branches(j: _Junctions, sk, tips, n_tips, require_branches, ov, sample, notes):
    """Phase 6: the arch ends grouped into branches, and their names (BCA, LCCA, LSA, ...)."""

    # Ends whose paths run in one vessel just before the main lumen share a trunk (the
    # brachiocephalic trunk, or a bovine BCA-LCCA origin).
    def same_trunk(a: int, b: int) -> bool:
        (pa, ra), (pb, rb) = j.trunk_probe[a], j.trunk_probe[b]
        return (
            abs(j.info[a] - j.info[b]) <= 15.0
            and np.linalg.norm(pa - pb) <= 0.5 * max(ra, rb) + 1.0
        )

    groups: list[list[int]] = []
    for i in j.arch:
        g = next((g for g in groups if any(same_trunk(i, k) for k in g)), None)
        if g is None:
            groups.append([i])
        else:
            g.append(i)
    names = arch_branch_names(len(groups))
    if len(groups) == 2 and len(groups[0]) >= 2:
        # Two ostia, the first one's trunk dividing: BCA and LCCA from one ostium (bovine).
        names[0] = "BCA+LCCA"
        notes.append("two arch ostia, the first dividing: a bovine arch (BCA+LCCA)")
    elif len(groups) == 2:
        notes.append("two arch branches: BCA and LCCA taken to share an ostium (bovine arch)")
    elif len(groups) > 3:
        notes.append(
            f"{len(groups)} arch branches: the extra ones are named {', '.join(names[2:-1])}"
        )
    if not groups:
        if require_branches:
            raise SampleError(
                sample,
                f"no arch branches found ({n_tips} vessel ends in "
                "all): this pipeline models the aorta with its head vessels",
                "check the mesh includes the arch branches, or name them in a sidecar",
            )
        notes.append("no arch branches found")
    for name, point in (ov.get("branches") or {}).items():
        gi = next(
            (g for g, members in enumerate(groups) if _nearest_tip(sk, tips, point) in members),
            None,
        )
        if gi is None:
            raise SampleError(
                sample,
                f"the sidecar's branch {name} is not near an arch branch end",
                "check its point",
            )
        names[gi] = name
    return groups, names


def _open_mesh(
    surface,
    loops,
    sk,
    tips,
    radii,
    m: _MainPath,
    cut_s,
    i_root,
    i_dist,
    groups,
    distal,
    sample,
    notes,
):
    """Phase 7: crop the mesh, then cut each capped end a little inside its cap. Returns the
    opened mesh, {end: loop index} for ends that were open already, and the groups and distal
    ends that were opened."""
    mesh = surface
    keep = m.points[len(m.points) // 2]
    if cut_s is not None:
        k = int(np.searchsorted(m.s, cut_s))
        a, b = m.points[max(k - 3, 0)], m.points[min(k + 3, len(m.points) - 1)]
        n = (b - a) / np.linalg.norm(b - a)
        mesh, _ = _cut_end(mesh, m.points[k], n, m.points[-1], keep)
        notes.append(f"cropped to the thorax at {cut_s:.0f} mm along the centerline")

    # On an open mesh each loop is the end whose tip lies nearest its centre.
    loop_of: dict[int, int] = {}
    for k, lp in enumerate(loops):
        d = [np.linalg.norm(sk.coords[t] - lp.center) for t in tips]
        i = int(np.argmin(d))
        if d[i] < 2.0 * lp.radius + 5.0:
            loop_of[i] = k

    # The inlet, the outlet and one end of each arch branch must open; another end of a
    # dividing branch, or a side end, that cannot be opened cleanly is left closed, with a note.
    essential = {i_root, i_dist}
    wanted = [i_root] + [i for g in groups for i in g] + distal + ([] if cut_s else [i_dist])
    left_closed = set()
    for i in wanted:
        tip = sk.coords[tips[i]]
        if i in loop_of:
            continue
        p = m.ids if i == i_root else m.tree.path(tips[i])  # the root's path runs away from it
        limit = 0.5 * sk.branch_length[i] if np.isfinite(sk.branch_length[i]) else 40.0
        try:
            mesh = _open_cap(mesh, sk.coords[p], tip, radii[i], limit, keep)
        except ValueError as exc:
            where = f"the end near {np.round(tip, 1).tolist()}"
            if i in essential:
                raise SampleError(
                    sample,
                    f"{where} could not be opened: {exc}",
                    "open the ends yourself or name them in a sidecar",
                ) from exc
            left_closed.add(i)
            notes.append(f"{where} was left closed: {exc}")
    groups = [[i for i in g if i not in left_closed] for g in groups]
    if not all(groups):
        raise SampleError(
            sample,
            "an arch branch could not be opened at any of its ends",
            "open the ends yourself or name them in a sidecar",
        )
    return mesh, loop_of, groups, [i for i in distal if i not in left_closed]


def _name_ends(
    mesh,
    sk,
    tips,
    m: _MainPath,
    up,
    cut_s,
    i_root,
    i_dist,
    j: _Junctions,
    groups,
    names,
    distal,
    loop_of,
    sample,
    notes,
) -> list[VesselEnd]:
    """Phase 8: each opening of the mesh matched to its end, named and described."""
    final = boundary_loops(mesh)
    used: set[int] = set()
    ends: list[VesselEnd] = []

    def take(i, name, role, branch=None, junction=0.0, point=None):
        point = sk.coords[tips[i]] if point is None else point
        d = [
            np.linalg.norm(lp.center - point) if k not in used else np.inf
            for k, lp in enumerate(final)
        ]
        k = int(np.argmin(d))
        if not np.isfinite(d[k]):
            raise SampleError(
                sample, f"no opening found for the {name} end", "check the mesh or give a sidecar"
            )
        used.add(k)
        lp = final[k]
        opened = (
            "crop"
            if role == "outlet" and cut_s is not None
            else ("loop" if i in loop_of else "cut")
        )
        path = sk.coords[m.tree.path(tips[i])] if role in ("branch", "other") else None
        ends.append(
            VesselEnd(
                name, role, lp.center, lp.normal, lp.radius, branch, float(junction), opened, path
            )
        )

    take(i_root, "inlet", "inlet")
    if cut_s is not None:
        take(
            i_dist,
            "outlet",
            "outlet",
            junction=cut_s,
            point=m.points[int(np.searchsorted(m.s, cut_s))],
        )
    else:
        take(i_dist, "outlet", "outlet", junction=m.s[-1])
    # The BCA runs to the patient's right, the side of the root (the ascending aorta lies to the
    # right of the descending one): across the body, from the outlet towards the root.
    across = m.points[0] - m.points[-1]
    across = across - (across @ up) * up

    def rightward(i):
        return -float(sk.coords[tips[i]] @ across)

    for name, g in zip(names, groups):
        if name == "BCA+LCCA" and len(g) == 2:
            g = sorted(g, key=rightward)
        for k, i in enumerate(g):
            if name == "BCA+LCCA" and len(g) == 2:  # the two vessels of a bovine trunk
                end_name = ("BCA", "LCCA")[k]
            else:
                end_name = name if len(g) == 1 else f"{name}_{k + 1}"
            take(i, end_name, "branch", name, j.info[i])
    for k, i in enumerate(sorted(distal, key=lambda i: j.info[i])):
        take(i, f"other_{k + 1}", "other", None, j.info[i])
    if len(final) != len(ends):
        notes.append(f"{len(final) - len(ends)} openings of the mesh match no vessel end")
    return ends


def open_ends(
    surface,
    sample: str,
    *,
    spacing: float = 1.0,
    distal_cut="auto",
    abdominal_margin_mm: float = 20.0,
    thoracic_descending_mm: float = 200.0,
    min_end_radius: float = 1.5,
    require_branches: bool = True,
    overrides: dict | None = None,
) -> OpenedAorta:
    """Find, open, name and (for whole aortas) crop the ends of a validated aorta surface.

    ``distal_cut``: ``"auto"`` crops above the first branch that joins the aorta below the arch
    (``abdominal_margin_mm`` above it), ``None`` never crops, a number crops at that abscissa (mm)
    along the centerline from the root. ``overrides`` (from the per-sample sidecar) may give
    ``inlet``, ``outlet`` and ``branches`` ({name: point}) near the ends, ``superior`` (a direction)
    and ``distal_cut_mm``.

    The phases, in order: the skeleton's tips (1), the root and the distal end (2), the main path
    (3), the junctions of the other ends (4), the distal cut of a whole aorta (5), the arch
    branches and their names (6), the opened mesh (7), the named ends (8).
    """
    ov = overrides or {}
    notes: list[str] = []
    loops = boundary_loops(surface)
    closed = surface.fill_holes(1e9) if loops else surface
    sk, tips = _skeleton_and_tips(surface, closed, sample, spacing, require_branches, ov)
    first = _Tree(sk, int(np.argmax(sk.radius)))  # rooted at the widest point: no path is empty
    radii = [_end_radius(sk, first.path(t), L) for t, L in zip(tips, sk.branch_length)]
    i_root, i_dist, up = _root_and_distal(sk, tips, radii, ov, sample, notes)
    m = _main_path(sk, tips, i_root, i_dist, up)
    j = _junctions(sk, tips, radii, i_root, i_dist, m, min_end_radius, up)
    if j.ignored:
        notes.append(f"{len(j.ignored)} thin end(s) (radius < {min_end_radius} mm) left closed")
    cut_s, distal = _distal_cut(
        ov.get("distal_cut_mm", distal_cut),
        j,
        m,
        radii,
        i_dist,
        abdominal_margin_mm,
        thoracic_descending_mm,
        sample,
        notes,
    )
    groups, names = _arch_branches(j, sk, tips, len(tips), require_branches, ov, sample, notes)
    mesh, loop_of, groups, distal = _open_mesh(
        surface, loops, sk, tips, radii, m, cut_s, i_root, i_dist, groups, distal, sample, notes
    )
    ends = _name_ends(
        mesh,
        sk,
        tips,
        m,
        up,
        cut_s,
        i_root,
        i_dist,
        j,
        groups,
        names,
        distal,
        loop_of,
        sample,
        notes,
    )
    main = m.points if cut_s is None else m.points[m.s <= cut_s]
    return OpenedAorta(mesh, ends, up, main, cut_s, notes)
