"""The head vessels as geometry: each arch branch's centerline from its ostium outward, with radii,
resampled to a fixed number of points, and its takeoff from the parent.

Input per branch: its refined centerlines (:class:`~ssm_lib.geometry.centerline.Centerline`,
one per vessel end of that branch, each running from the end inward to where it leaves the
parent, as stage 01 computes them), the ostium loop's points and the parent centerline.

Rules (lengths in mm of the input, before any scaling):

- **start**: where the branch centerline crosses the ostium plane (the plane fitted to the ostium
  loop, its normal pointing out along the branch); a centerline that stops short of the plane is
  extended straight back to it. In an ostium shared by two branches (a bovine arch) a branch that
  runs inside the other one first starts where the two centerlines part, its own takeoff.
- **length**: whichever comes first: ``max_length``; the end of the centerline (what the
  segmentation holds); a division (the branch has several ends, e.g. the BCA's right subclavian
  and right carotid: its trunk runs to where their centerlines part). A vessel shorter than
  ``min_length`` fails its sample.
- **points**: ``k`` points spread evenly over that length; the radius at each is the centerline's,
  the radius of the maximal inscribed sphere (stage 01 caps it at 1.2 times the branch's own
  median near the junction, where the sphere would grow into the blend).
- **takeoff**: the ostium loop's centroid and normal, and the angle (degrees) between the
  vessel's first ``takeoff_mm`` and the parent centerline's tangent (root to outlet) at the
  parent point nearest the ostium centroid: 90 for a vessel leaving square to the parent.

Two centerlines have parted where one is farther from the other than half its local radius (the
two are refined separately, so along a shared trunk they lie within a fraction of a radius).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ssm_lib.errors import SampleError
from ssm_lib.geometry.centerline import Centerline, arc_length

#: canonical slots, in order from the root; a further arch branch (ARCH4, ...) comes before LSA
CANONICAL = ("BCA", "LCCA", "LSA")
#: why a vessel ends where it does
STOPS = ("max_length", "segmentation_end", "division")


@dataclass(frozen=True)
class Vessel:
    """One head vessel of one sample, from its ostium outward (mm).

    ``points`` (k, 3), ``radius`` (k,): evenly spread over ``length``; ``ostium_center`` and
    ``ostium_normal`` (unit, out along the vessel) of its ostium loop; ``takeoff_angle`` degrees;
    ``stop``: one of :data:`STOPS`; ``shared``: the ostium is shared with another branch."""

    branch: str
    points: np.ndarray
    radius: np.ndarray
    length: float
    ostium_center: np.ndarray
    ostium_normal: np.ndarray
    takeoff_angle: float
    stop: str
    shared: bool = False

    def scaled(self, factor: float, origin: np.ndarray) -> Vessel:
        """The vessel scaled by ``factor`` about ``origin`` (the scale stage's transform)."""
        o = np.asarray(origin, float)
        return Vessel(
            self.branch,
            o + factor * (self.points - o),
            factor * self.radius,
            factor * self.length,
            o + factor * (self.ostium_center - o),
            self.ostium_normal,
            self.takeoff_angle,
            self.stop,
            self.shared,
        )


def slot_order(names: Sequence[str]) -> list[str]:
    """Branch names in slot order: BCA, LCCA, any further arch branch (ARCH4, ...), LSA."""

    def key(n: str) -> tuple[int, str]:
        if n == "LSA":
            return (3, n)
        return (0, n) if n == "BCA" else (1, n) if n == "LCCA" else (2, n)

    return sorted(set(names), key=key)


def ostium_plane(points: np.ndarray, outward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, unit normal) of the plane fitted to an ostium loop's points; the normal is
    the one with a positive component along ``outward`` (a vector pointing into the branch)."""
    p = np.asarray(points, float)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[-1]
    return c, (n if np.dot(n, outward) >= 0 else -n)


def _at(cl: Centerline, s: float) -> tuple[np.ndarray, float]:
    """Point and radius at arc length ``s`` of ``cl`` (linear between its points)."""
    p = np.array([np.interp(s, cl.abscissa, cl.points[:, k]) for k in range(3)])
    return p, float(np.interp(s, cl.abscissa, cl.radius))


def _sub(cl: Centerline, s0: float, s1: float | None = None) -> Centerline:
    """The part of ``cl`` between arc lengths ``s0`` and ``s1``, re-based to start at 0."""
    s1 = cl.abscissa[-1] if s1 is None else s1
    inner = (cl.abscissa > s0) & (cl.abscissa < s1)
    a, ra = _at(cl, s0)
    b, rb = _at(cl, s1)
    pts = np.vstack([a, cl.points[inner], b])
    rad = np.concatenate([[ra], cl.radius[inner], [rb]])
    return Centerline(pts, rad, arc_length(pts))


def outward(cl: Centerline) -> Centerline:
    """A branch centerline as stage 01 stores it (end -> parent) turned to run parent -> end."""
    pts = cl.points[::-1].copy()
    return Centerline(pts, cl.radius[::-1].copy(), arc_length(pts))


def _from_plane(cl: Centerline, center: np.ndarray, normal: np.ndarray) -> Centerline:
    """``cl`` (running outward) from where it crosses to the branch side of the plane (center,
    normal) through the ostium: of its crossings, the one nearest ``center`` (the plane is
    infinite: a path that starts in another branch's ostium, as stage 01's may when the cohort
    stage took two branches for one, crosses it there too); extended straight back to the plane
    when it starts beyond it."""
    h = (cl.points - center) @ normal
    above = np.flatnonzero(h >= 0)
    if len(above) == 0:  # never leaves the parent side: nothing of it is the vessel
        return Centerline(cl.points[-1:], cl.radius[-1:], np.zeros(1))
    # the candidates: each first point past a crossing, and the start if it is beyond already
    ups = np.flatnonzero((h[:-1] < 0) & (h[1:] >= 0)) + 1
    t = h[ups - 1] / (h[ups - 1] - h[ups])
    at = cl.points[ups - 1] + t[:, None] * (cl.points[ups] - cl.points[ups - 1])
    cand, where = list(ups), list(at)
    if h[0] >= 0:
        cand.insert(0, 0)
        where.insert(0, cl.points[0])
    j = int(cand[np.argmin(np.linalg.norm(np.asarray(where) - center, axis=1))])
    if j == 0:
        d = cl.points[min(2, len(cl.points) - 1)] - cl.points[0]
        d = d / max(np.linalg.norm(d), 1e-12)
        along = float(d @ normal)
        back = h[0] / along if along > 1e-3 else 0.0
        pts = np.vstack([cl.points[0] - back * d, cl.points])
        rad = np.concatenate([[cl.radius[0]], cl.radius])
        return Centerline(pts, rad, arc_length(pts))
    t = h[j - 1] / (h[j - 1] - h[j])
    s0 = cl.abscissa[j - 1] + t * (cl.abscissa[j] - cl.abscissa[j - 1])
    return _sub(cl, s0)


def parting(a: Centerline, b: Centerline) -> float:
    """Arc length along ``a`` where it parts from ``b``: the first point of ``a`` farther from
    ``b`` than half its radius, from where on it stays so (``a``'s length if it never does)."""
    from scipy.spatial import cKDTree

    dense = _dense(b)
    d, _ = cKDTree(dense).query(a.points)
    apart = d > 0.5 * a.radius
    if not apart.any():
        return float(a.abscissa[-1])
    close = np.flatnonzero(~apart)
    if len(close) == 0:
        return 0.0
    last_close = int(close[-1])
    if last_close == len(apart) - 1:
        return float(a.abscissa[-1])
    return float(a.abscissa[last_close + 1])


def _dense(cl: Centerline, step: float = 0.25) -> np.ndarray:
    if len(cl.points) < 2:
        return cl.points
    q = np.append(np.arange(0.0, cl.abscissa[-1], step), cl.abscissa[-1])
    return np.column_stack([np.interp(q, cl.abscissa, cl.points[:, k]) for k in range(3)])


def takeoff_angle(path: Centerline, parent: Centerline, at: np.ndarray, span: float) -> float:
    """Degrees between ``path``'s direction over its first ``span`` mm and the parent
    centerline's tangent (root to outlet) at its point nearest ``at``."""
    q, _ = _at(path, min(span, float(path.abscissa[-1])))
    d = q - path.points[0]
    i = int(np.argmin(np.linalg.norm(parent.points - at, axis=1)))
    j0, j1 = max(i - 2, 0), min(i + 2, len(parent.points) - 1)
    t = parent.points[j1] - parent.points[j0]
    cos = float(d @ t) / max(np.linalg.norm(d) * np.linalg.norm(t), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def extract_vessel(
    sample: str,
    branch: str,
    centerlines: Sequence[Centerline],
    ostium_points: np.ndarray,
    parent: Centerline,
    *,
    k: int = 24,
    max_length: float = 40.0,
    min_length: float = 5.0,
    takeoff_mm: float = 5.0,
    host: Sequence[Centerline] = (),
    shared: bool = False,
) -> Vessel:
    """The vessel ``branch`` of ``sample`` by the rules of this module. ``centerlines``: the
    branch's centerlines as stage 01 stores them (end -> parent); ``host``: in an ostium shared
    with another branch that this one runs inside first (the LCCA inside the BCA of a bovine
    arch), that branch's centerlines. Raises :class:`SampleError` for a vessel shorter than
    ``min_length``."""
    if not centerlines:
        raise SampleError(sample, f"no centerline for the {branch}", "check stage 01's branches")
    if k < 2:
        raise ValueError(f"k must be at least 2 (got {k})")
    paths = [outward(c) for c in centerlines]
    inward = paths[0].points[-1] - paths[0].points[0]
    center, normal = ostium_plane(ostium_points, inward)
    paths = [_from_plane(p, center, normal) for p in paths]
    start = 0.0
    if host:
        hosts = [_from_plane(outward(c), center, normal) for c in host]
        start = min(parting(paths[0], h) for h in hosts)
        paths = [_sub(p, min(start, float(p.abscissa[-1]))) for p in paths]
    trunk = paths[0]
    available = float(trunk.abscissa[-1])
    division = min((parting(trunk, p) for p in paths[1:]), default=np.inf)
    length, stop = min(
        (max_length, "max_length"), (available, "segmentation_end"), (division, "division")
    )
    length = float(length)
    if length < min_length:
        why = {
            "segmentation_end": "the segmentation ends there",
            "division": "it divides there",
            "max_length": "the maximum length",
        }[stop]
        raise SampleError(
            sample,
            f"the {branch} runs {length:.1f} mm from its ostium ({why}); the minimum is "
            f"{min_length:g} mm",
            "segment more of the vessel, or lower min_length",
        )
    q = np.linspace(0.0, length, k)
    pts = np.column_stack([np.interp(q, trunk.abscissa, trunk.points[:, j]) for j in range(3)])
    rad = np.interp(q, trunk.abscissa, trunk.radius)
    sub = Centerline(pts, rad, q)
    angle = takeoff_angle(sub, parent, center, takeoff_mm)
    return Vessel(branch, pts, rad, length, center, normal, angle, stop, shared)


def split_shared(
    sample: str, centerlines: Mapping[str, Sequence[Centerline]], parent: Centerline
) -> dict[str, list[Centerline]]:
    """Centerlines of a branch group the cohort stage named ``BCA+LCCA`` (a bovine trunk: one
    vessel leaves the aorta, the LCCA comes off it) shared out between the two: the path whose
    end lies farthest along the parent (toward the outlet) is the LCCA's, the others the BCA's
    (its right subclavian and carotid). Groups of one name are kept as they are."""
    out: dict[str, list[Centerline]] = {}
    for name, paths in centerlines.items():
        members = slot_order(name.split("+"))
        if len(members) == 1:
            out.setdefault(name, []).extend(paths)
            continue
        if len(members) > 2 or len(paths) < 2:
            raise SampleError(
                sample,
                f"the branch group {name} has {len(paths)} vessel ends for {len(members)} vessels",
                "name its vessel ends one by one (a sidecar file) so each vessel has its own",
            )
        at = [int(np.argmin(np.linalg.norm(parent.points - p.points[0], axis=1))) for p in paths]
        order = np.argsort([parent.abscissa[i] for i in at], kind="stable")
        out.setdefault(members[0], []).extend(paths[i] for i in order[:-1])
        out.setdefault(members[1], []).append(paths[order[-1]])
    return out


def extract_vessels(
    sample: str,
    centerlines: Mapping[str, Sequence[Centerline]],
    loops: Sequence[tuple[str, np.ndarray]],
    parent: Centerline,
    *,
    required: Sequence[str] = CANONICAL,
    **kw,
) -> dict[str, Vessel]:
    """Every arch branch of one sample: ``{branch: Vessel}`` in slot order. ``centerlines``:
    ``{branch: [Centerline, ...]}`` (stage 01's, end -> parent); ``loops``: (loop name, points)
    for each ostium loop, a shared ostium named ``BCA+LCCA``. A branch of ``required`` with no
    loop or no centerline fails the sample; ``kw`` go to :func:`extract_vessel`."""
    centerlines = split_shared(sample, centerlines, parent)
    owner: dict[str, tuple[np.ndarray, list[str]]] = {}
    for name, pts in loops:
        members = slot_order(name.split("+"))
        for m in members:
            owner[m] = (np.asarray(pts, float), members)
    missing = [b for b in required if b not in owner]
    if missing:
        have = ", ".join(slot_order(owner)) or "none"
        raise SampleError(
            sample,
            f"no {' or '.join(missing)} among its arch branches (has {have})",
            "the model needs one vessel per slot; check the cohort stage's branch names",
        )
    endless = [b for b in required if b not in centerlines]
    if endless:
        have = ", ".join(slot_order(centerlines)) or "none"
        raise SampleError(
            sample,
            f"no vessel end comes through the {' or '.join(endless)} ostium (the vessel ends "
            f"found reach the {have} ostia only), so it has no centerline",
            "check that the vessel is open at its end in the mesh, or name its end in a sidecar",
        )
    out: dict[str, Vessel] = {}
    for b in slot_order(set(owner) & set(centerlines)):
        pts, members = owner[b]
        host: list[Centerline] = []
        if len(members) > 1 and members.index(b) > 0:  # runs inside the first member first
            host = list(centerlines[members[0]])
        out[b] = extract_vessel(
            sample, b, centerlines[b], pts, parent, host=host, shared=len(members) > 1, **kw
        )
    return out
