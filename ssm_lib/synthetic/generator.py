"""Synthetic thoracic aortas with head vessels and their ground truth: the embedded default cohort.

Each sample is ONE manifold triangle surface (``pyvista.PolyData``, mm) of a thoracic aorta (the
*parent*: ascending aorta, a non-planar arch, descending aorta) with its head vessels, blended
smoothly at the junctions as a segmentation would give, plus the ground truth that later stages
must recover (centerlines with radii, ostium curves, per-vertex labels, vessel ends, cohort factors).

Frame (RAS, right-handed, mm)
-----------------------------
``+x`` towards the patient's right, ``+y`` anterior, ``+z`` superior. The inlet (aortic root) centre
is the origin and the ascending aorta leaves it along ``+z``. The arch is built in a local frame
``(u, w, z)``: ``u`` is the horizontal direction from the ascending to the descending aorta,
``u = (-cos a, -sin a, 0)`` with ``a = arch_azimuth_deg`` (45 degrees: left-posterior), and
``w = z x u`` (for the default ``a``: right-posterior); ``arch_out_of_plane`` bends the arch out
of the plane of the ascending and descending aortas: its apex is displaced by that much along ``w``.
Branch directions are given in world RAS.

Parent centerline (arc length ``s`` from the root)
--------------------------------------------------
ascending: straight, ``ascending_length`` along ``+z``; arch: half ellipse of half-width
``arch_radius`` (along ``u``) and height ``arch_height`` (along ``z``),
``u = R (1 - cos t)``, ``z = L_asc + H sin t``, ``w = A sin(t)**2``, ``t in [0, pi]``
(C1 with both straight parts); descending: straight, ``descending_length`` along ``-z``. Radius:
a cosine taper from ``root_radius`` at the root to ``descending_radius`` at the end of the arch,
constant after it, plus an optional aneurysm
``aneurysm_amplitude * exp(-((s - s_a) / aneurysm_extent)**2 / 2)`` (``s_a`` =
``aneurysm_location`` x total length; the extent is the gaussian's standard deviation in mm),
plus a small seeded smooth modulation of amplitude ``noise_amplitude``.

Branches
--------
BCA, LCCA, LSA (and the left vertebral artery "LVA" between LCCA and LSA for the ``four_branch``
variant) are straight tubes of constant radius starting on the parent centerline at the arc-length
fraction ``*_position`` of the arch, along ``*_direction``. ``*_length`` is measured from where the
branch centerline leaves the parent tube. Variant ``bovine``: BCA and LCCA share one ostium; the LCCA
starts on the BCA centerline ``bovine_trunk_length`` mm beyond where the BCA leaves the parent.
Recorded branch centerlines start at their origin (inside the parent, or inside the BCA).

Surface
-------
Implicit: per tube ``f_i(p) = |p - c_i(s*)| - r_i(s*)`` with ``c_i(s*)`` the nearest point of the
tube's polyline centerline (clamped at ``+far`` mm); union by the polynomial smooth minimum
``smin(a, b) = mix(b, a, h) - k h (1 - h)``, ``h = clip(1/2 + (b - a) / (2k), 0, 1)``,
``k = blend_radius``; tubes extended 3 mm past their ends; flying edges on a ``grid_spacing`` grid;
windowed-sinc smoothing; then every vertex is projected back onto the zero set (Newton steps), so the
surface lies on the implicit surface to ~1e-4 mm; each end is cut by its plane limited to a sphere
around the end (``vtkClipPolyData`` on ``max(-n.(p - o), |p - o| - R)``, exact on the plane);
"closed" ends are then capped by flat concentric rings.

Ostium (definition)
-------------------
The ostium of a branch is the curve on the surface where the parent's tube distance equals the
branch's tube distance, ``f_parent = f_branch`` (the bisector of the two tubes in the blended
junction). It is the zero contour of ``f_parent - f_branch`` on the final mesh (linear
interpolation on the mesh edges, so it lies on the mesh), ordered into one closed loop; of several
loops the one around the branch's exit from the parent is kept. For the bovine variant the shared
ostium uses ``f_branch = min(f_BCA, f_LCCA)`` and is recorded once, naming both branches.

Labels
------
``point_data["label"]`` (int8): argmin of the tube distances: 0 parent, 1 BCA, 2 LCCA, 3 LSA,
4 LVA (fourth branch). In the bovine case LCCA vertices are those nearer the LCCA than the BCA tube.

Cohort
------
``cohort_params`` draws the known factors ``COHORT_FACTORS`` exactly uncorrelated across the cohort
(and uncorrelated with the bovine indicator): seeded standard normal scores, orthogonalised
against the constant and the bovine indicator by QR, each column rescaled to a fixed half range.
Samples ``synth_004``, ``synth_012``, ``synth_020`` are bovine in the default cohort (n=24,
``bovine_fraction=0.125``); the others are normal. Other parameters get a small seeded jitter.
Everything is deterministic for a seed; no global random state is used. No file I/O here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyvista as pv
from scipy.spatial import cKDTree

__all__ = [
    "AortaParams",
    "SyntheticAorta",
    "Ostium",
    "VesselEnd",
    "COHORT_FACTORS",
    "FACTOR_RANGES",
    "LABELS",
    "make_aorta",
    "cohort_params",
    "make_cohort",
    "sample_ids",
]

SCHEMA_VERSION = 1

#: label value per vessel name
LABELS: dict[str, int] = {"parent": 0, "BCA": 1, "LCCA": 2, "LSA": 3, "LVA": 4}

#: known factors varied across the default cohort (AortaParams field names)
COHORT_FACTORS: tuple[str, ...] = (
    "ascending_length",
    "arch_radius",
    "arch_out_of_plane",
    "aneurysm_amplitude",
)

#: (centre, half range) in mm of each factor across the cohort: clearly different magnitudes
FACTOR_RANGES: dict[str, tuple[float, float]] = {
    "ascending_length": (60.0, 16.0),
    "arch_radius": (34.0, 8.0),
    "arch_out_of_plane": (8.0, 5.0),
    "aneurysm_amplitude": (4.0, 3.0),
}

_EXTENSION = 3.0  # mm, tubes continue past their ends so the cut is through a clean cylinder
_CENTERLINE_STEP = 0.5  # mm, polyline spacing of every centerline
_JSON_DECIMALS = 6


@dataclass(frozen=True)
class AortaParams:
    """Generating parameters of one synthetic aorta (lengths and radii in mm, angles in degrees).

    Directions are (x, y, z) in world RAS and need not be unit vectors. Positions are arc-length
    fractions along the arch (0 = top of the ascending aorta, 1 = top of the descending aorta).
    """

    ascending_length: float = 60.0  # root to the start of the arch
    arch_radius: float = 34.0  # half arch width (ascending to descending axis distance / 2)
    arch_height: float = 30.0  # arch apex above the end of the ascending aorta
    arch_out_of_plane: float = (
        8.0  # displacement of the arch apex out of the asc./desc. plane (along w)
    )
    arch_azimuth_deg: float = 45.0  # angle of u (ascending -> descending) from -x towards -y
    descending_length: float = 150.0  # top of the descending aorta down to the outlet
    root_radius: float = 15.0
    descending_radius: float = 11.0
    aneurysm_location: float | None = None  # fraction of the parent centerline length
    aneurysm_amplitude: float = 0.0  # added radius at the aneurysm centre
    aneurysm_extent: float = 15.0  # gaussian standard deviation along the centerline
    bca_radius: float = 6.0
    lcca_radius: float = 4.0
    lsa_radius: float = 4.5
    lva_radius: float = 2.5
    bca_length: float = 45.0
    lcca_length: float = 55.0
    lsa_length: float = 50.0
    lva_length: float = 40.0
    bca_position: float = 0.25
    lcca_position: float = 0.42
    lsa_position: float = 0.62
    lva_position: float = 0.52
    bca_direction: tuple[float, float, float] = (0.3, 0.1, 1.0)
    lcca_direction: tuple[float, float, float] = (-0.15, 0.05, 1.0)
    lsa_direction: tuple[float, float, float] = (-0.45, -0.1, 1.0)
    lva_direction: tuple[float, float, float] = (-0.25, -0.2, 1.0)
    bovine_trunk_length: float = 12.0  # BCA trunk length before the LCCA leaves it (bovine)
    bovine_lcca_direction: tuple[float, float, float] = (-0.35, 0.0, 1.0)
    variant: str = "normal"  # "normal" | "bovine" | "four_branch"
    ends: str = "open"  # "open" | "closed"
    blend_radius: float = 2.0  # smooth-min k at the junctions
    grid_spacing: float = 1.0  # marching grid
    smoothing_iterations: int = 20
    noise_amplitude: float = 0.3  # seeded smooth radius modulation of the parent
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of all fields (tuples as lists)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AortaParams:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"AortaParams: unknown parameter(s) {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)

    def branch_names(self) -> tuple[str, ...]:
        """Branch names in order along the arch from the root."""
        if self.variant == "four_branch":
            return ("BCA", "LCCA", "LVA", "LSA")
        return ("BCA", "LCCA", "LSA")

    def validate(self) -> None:
        """Raise ValueError naming the offending parameter if the geometry would be invalid."""
        if self.variant not in ("normal", "bovine", "four_branch"):
            raise ValueError(
                f"AortaParams.variant={self.variant!r}: use 'normal', 'bovine' or 'four_branch'"
            )
        if self.ends not in ("open", "closed"):
            raise ValueError(f"AortaParams.ends={self.ends!r}: use 'open' or 'closed'")
        for name in (
            "ascending_length",
            "arch_radius",
            "arch_height",
            "descending_length",
            "root_radius",
            "descending_radius",
            "aneurysm_extent",
            "grid_spacing",
            "blend_radius",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"AortaParams.{name}={getattr(self, name)} must be > 0 mm")
        if self.aneurysm_amplitude < 0:
            raise ValueError(
                f"AortaParams.aneurysm_amplitude={self.aneurysm_amplitude} must be >= 0 mm"
            )
        if self.aneurysm_location is not None and not 0.0 <= self.aneurysm_location <= 1.0:
            raise ValueError(
                f"AortaParams.aneurysm_location={self.aneurysm_location} must be in [0, 1] or None"
            )
        if self.ascending_length + self.arch_height - self.descending_length >= 0:
            raise ValueError(
                "AortaParams: descending_length must take the outlet below the root level "
                f"(needs > ascending_length + arch_height = {self.ascending_length + self.arch_height})"
            )
        r_max = max(self.root_radius, self.descending_radius) + self.aneurysm_amplitude
        # the inner side of the arch must not fold: curvature radius of the centreline > tube radius
        rho = min(self.arch_radius**2 / self.arch_height, self.arch_height**2 / self.arch_radius)
        if rho <= 1.05 * r_max:
            raise ValueError(
                f"AortaParams: arch too tight (min curvature radius {rho:.1f} mm <= tube "
                f"radius {r_max:.1f} mm); increase arch_radius/arch_height"
            )
        if self.arch_radius <= r_max:
            raise ValueError(
                f"AortaParams.arch_radius={self.arch_radius}: ascending and descending tubes overlap"
            )
        pos = [getattr(self, b.lower() + "_position") for b in self.branch_names()]
        if not all(0.0 < p < 1.0 for p in pos) or list(pos) != sorted(pos):
            raise ValueError(
                f"AortaParams: branch positions {pos} must increase along the arch within (0, 1)"
            )


@dataclass
class Ostium:
    """Ground-truth ostium: ``points`` ndarray of shape (m, 3), an ordered closed loop (first point
    not repeated) on the surface; ``branches`` names the branch(es) leaving through it."""

    name: str
    branches: tuple[str, ...]
    points: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "branches": list(self.branches), "points": _round(self.points)}


@dataclass
class VesselEnd:
    """One vessel end: the cut plane's centre and outward unit normal, and the tube radius there (mm)."""

    name: str  # "inlet", "outlet" or a branch name
    vessel: str  # "parent" or the branch name
    center: np.ndarray  # (3,)
    normal: np.ndarray  # (3,), pointing out of the vessel
    radius: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "vessel": self.vessel,
            "center": _round(self.center),
            "normal": _round(self.normal),
            "radius": round(float(self.radius), _JSON_DECIMALS),
        }


@dataclass
class SyntheticAorta:
    """A synthetic aorta and its ground truth.

    Attributes: ``mesh`` (pv.PolyData, mm, triangles only, no extra arrays), ``params``,
    ``centerlines`` (dict name -> (points ndarray (n, 3), radii ndarray (n,))), ``ostia``
    (list of :class:`Ostium`), ``ends`` (list of :class:`VesselEnd`), ``labels`` (int8 ndarray
    (n_points,)), ``factors`` (dict factor name -> value), ``sample_id``.
    """

    mesh: pv.PolyData
    params: AortaParams
    centerlines: dict[str, tuple[np.ndarray, np.ndarray]]
    ostia: list[Ostium]
    ends: list[VesselEnd]
    labels: np.ndarray
    factors: dict[str, float]
    sample_id: str | None = None
    timing: dict[str, float] = field(default_factory=dict, repr=False, compare=False)

    def ground_truth(self) -> dict[str, Any]:
        """JSON-serialisable ground truth (floats rounded to 1e-6 mm)."""
        return {
            "schema_version": SCHEMA_VERSION,
            "sample_id": self.sample_id,
            "frame": "RAS (x right, y anterior, z superior), mm",
            "params": self.params.to_dict(),
            "factors": {k: round(float(v), _JSON_DECIMALS) for k, v in self.factors.items()},
            "labels": dict(LABELS),
            "centerlines": {
                k: {"points": _round(p), "radii": _round(r)}
                for k, (p, r) in self.centerlines.items()
            },
            "ostia": [o.to_dict() for o in self.ostia],
            "ends": [e.to_dict() for e in self.ends],
        }

    def ground_truth_json(self) -> str:
        """Canonical JSON (sorted keys, compact) of :meth:`ground_truth`."""
        return json.dumps(self.ground_truth(), sort_keys=True, separators=(",", ":"))

    def to_polydata(self) -> pv.PolyData:
        """Copy of the mesh with point_data["label"] (int8) and field_data["ground_truth"] (JSON)."""
        out = self.mesh.copy(deep=True)
        out.point_data["label"] = self.labels.astype(np.int8)
        out.field_data["ground_truth"] = np.array([self.ground_truth_json()])
        return out


# ----------------------------------------------------------------------------------------------
# helpers


def _round(a) -> Any:
    return np.round(np.asarray(a, dtype=float), _JSON_DECIMALS).tolist()


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _frame(params: AortaParams) -> np.ndarray:
    """3x3 matrix whose columns are the world coordinates of the local axes (u, w, z)."""
    a = math.radians(params.arch_azimuth_deg)
    u = np.array([-math.cos(a), -math.sin(a), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    w = np.cross(z, u)
    return np.column_stack([u, w, z])


def _resample(poly: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a fine polyline at uniform arc length; returns points (n, 3) and arc lengths (n,)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(round(s[-1] / step)) + 1)
    su = np.linspace(0.0, s[-1], n)
    pts = np.column_stack([np.interp(su, s, poly[:, i]) for i in range(3)])
    return pts, su


def _smin(a, b, k):
    """Polynomial smooth minimum and its partial derivatives (d/da, d/db)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + h * (a - b) - k * h * (1.0 - h), h, 1.0 - h


class _Tube:
    """Tube distance ``f(p) = |p - c(s*)| - r(s*)`` around a polyline, clamped at ``far``."""

    def __init__(self, name: str, points: np.ndarray, radii: np.ndarray, far: float):
        self.name = name
        self.points = np.ascontiguousarray(points, dtype=float)
        self.radii = np.ascontiguousarray(radii, dtype=float)
        self.far = float(far)
        self.bound = float(self.radii.max()) + self.far
        self.tree = cKDTree(self.points)
        self.lo = self.points.min(axis=0) - self.bound
        self.hi = self.points.max(axis=0) + self.bound

    def evaluate(self, p: np.ndarray, gradient: bool = False):
        p = np.asarray(p, dtype=float)
        f = np.full(len(p), self.far)
        g = np.zeros((len(p), 3)) if gradient else None
        d, j = self.tree.query(p, distance_upper_bound=self.bound)
        idx = np.nonzero(np.isfinite(d))[0]
        if idx.size == 0:
            return f, g
        q = p[idx]
        jj = j[idx]
        n = len(self.points)
        best = np.full(len(idx), np.inf)
        best_r = np.zeros(len(idx))
        best_x = np.zeros((len(idx), 3))
        for off in (-1, 0):  # the two segments around the nearest vertex
            a = np.clip(jj + off, 0, n - 2)
            A = self.points[a]
            AB = self.points[a + 1] - A
            t = np.clip(np.einsum("ij,ij->i", q - A, AB) / np.einsum("ij,ij->i", AB, AB), 0.0, 1.0)
            X = A + t[:, None] * AB
            dist = np.linalg.norm(q - X, axis=1)
            better = dist < best
            best = np.where(better, dist, best)
            best_r = np.where(
                better, self.radii[a] + t * (self.radii[a + 1] - self.radii[a]), best_r
            )
            best_x[better] = X[better]
        f[idx] = np.minimum(best - best_r, self.far)
        if gradient:
            gg = (q - best_x) / np.maximum(best, 1e-12)[:, None]
            gg[best - best_r >= self.far] = 0.0
            g[idx] = gg
        return f, g


def _union(tubes: list[_Tube], p: np.ndarray, k: float, gradient: bool = False):
    """Smooth union of the tubes at points p: values (n,) and, optionally, gradients (n, 3)."""
    F, G = tubes[0].evaluate(p, gradient)
    for t in tubes[1:]:
        f, g = t.evaluate(p, gradient)
        F, wa, wb = _smin(F, f, k)
        if gradient:
            G = wa[:, None] * G + wb[:, None] * g
    return F, G


# ----------------------------------------------------------------------------------------------
# geometry


def _parent_centerline(params: AortaParams, rng: np.random.Generator):
    """Parent centerline in local (u, w, z) coordinates, extended by _EXTENSION at both ends.

    Returns points (n, 3), radii (n,), arc length s (n,, 0 at the root, negative on the extension),
    total length L, and the arc lengths where the arch starts and ends.
    """
    la, R, H, A = (
        params.ascending_length,
        params.arch_radius,
        params.arch_height,
        params.arch_out_of_plane,
    )
    fine = 0.05
    asc = np.column_stack([np.zeros(2), np.zeros(2), [-_EXTENSION, la]])
    asc = _densify(asc, fine)
    t = np.linspace(0.0, math.pi, 20001)
    arch = np.column_stack([R * (1 - np.cos(t)), A * np.sin(t) ** 2, la + H * np.sin(t)])
    z_end = la - params.descending_length
    desc = _densify(np.array([[2 * R, 0.0, la], [2 * R, 0.0, z_end - _EXTENSION]]), fine)
    poly = np.vstack([asc, arch[1:], desc[1:]])
    pts, s = _resample(poly, _CENTERLINE_STEP)
    s = s - _EXTENSION
    arch_len = float(np.sum(np.linalg.norm(np.diff(arch, axis=0), axis=1)))
    s_arch0, s_arch1 = la, la + arch_len
    L = s_arch1 + params.descending_length
    r = _parent_radius(params, np.clip(s, 0.0, L), L, s_arch1, rng)
    return pts, r, s, L, s_arch0, s_arch1


def _densify(poly: np.ndarray, step: float) -> np.ndarray:
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * np.linspace(0, 1, n + 1)[1:, None])
    return np.vstack(out)


def _parent_radius(params: AortaParams, s, L, s_arch1, rng):
    x = np.clip(s / s_arch1, 0.0, 1.0)
    taper = 0.5 * (1.0 + np.cos(math.pi * x))
    r = params.descending_radius + (params.root_radius - params.descending_radius) * taper
    if params.aneurysm_location is not None and params.aneurysm_amplitude > 0:
        sa = params.aneurysm_location * L
        r = r + params.aneurysm_amplitude * np.exp(-0.5 * ((s - sa) / params.aneurysm_extent) ** 2)
    if params.noise_amplitude > 0:
        phase = rng.uniform(0, 2 * math.pi, 3)
        weight = rng.normal(size=3)
        weight = weight / np.sqrt(np.sum(weight**2))
        mod = sum(
            w * np.sin(2 * math.pi * (j + 2) * s / L + ph)
            for j, (w, ph) in enumerate(zip(weight, phase))
        )
        r = r + params.noise_amplitude * mod
    return r


def _exit_distance(tube: _Tube, origin: np.ndarray, d: np.ndarray) -> float:
    """Distance along the ray origin + tau d (origin inside the tube) where it leaves the tube."""
    lo, hi = 0.0, 2.0 * float(tube.radii.max()) + 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        f, _ = tube.evaluate((origin + mid * d)[None])
        lo, hi = (mid, hi) if f[0] < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def _build(params: AortaParams, rng: np.random.Generator):
    """Centerlines (local frame), tubes and ends of one aorta."""
    far = 2.0 * params.blend_radius + 2.0 * params.grid_spacing + 2.0
    Rw = _frame(params)
    pts, r, s, L, s_arch0, s_arch1 = _parent_centerline(params, rng)
    parent = _Tube("parent", pts, r, far)
    keep = (s >= -1e-9) & (s <= L + 1e-9)
    centerlines = {"parent": (pts[keep], r[keep])}
    ends = [
        ("inlet", "parent", pts[keep][0], -_unit(pts[keep][1] - pts[keep][0]), r[keep][0]),
        ("outlet", "parent", pts[keep][-1], _unit(pts[keep][-1] - pts[keep][-2]), r[keep][-1]),
    ]
    tubes = [parent]
    exits = {}
    for name in params.branch_names():
        key = name.lower()
        radius = getattr(params, key + "_radius")
        length = getattr(params, key + "_length")
        if params.variant == "bovine" and name == "LCCA":
            host_pts, host_tube = centerlines["BCA"][0], tubes[1]
            tau0 = exits["BCA"][1] + params.bovine_trunk_length
            origin = host_pts[0] + tau0 * _unit(host_pts[-1] - host_pts[0])
            direction = Rw.T @ _unit(params.bovine_lcca_direction)
        else:
            host_tube = parent
            sb = s_arch0 + getattr(params, key + "_position") * (s_arch1 - s_arch0)
            origin = np.array([np.interp(sb, s, pts[:, i]) for i in range(3)])
            direction = Rw.T @ _unit(getattr(params, key + "_direction"))
        tau_exit = _exit_distance(host_tube, origin, direction)
        tau_end = tau_exit + length
        n = max(2, int(round((tau_end + _EXTENSION) / _CENTERLINE_STEP)) + 1)
        tau = np.linspace(0.0, tau_end + _EXTENSION, n)
        bp = origin + tau[:, None] * direction
        br = np.full(n, float(radius))
        tubes.append(_Tube(name, bp, br, far))
        inside = tau <= tau_end + 1e-9
        cl = (
            np.vstack([bp[inside], (origin + tau_end * direction)[None]])
            if tau[inside][-1] < tau_end - 1e-9
            else bp[inside]
        )
        centerlines[name] = (cl, np.full(len(cl), float(radius)))
        exits[name] = (origin + tau_exit * direction, tau_exit, host_tube.name)
        ends.append((name, name, origin + tau_end * direction, direction, float(radius)))
    return Rw, tubes, centerlines, ends, exits, L


#: the grid's union field is evaluated exactly where it may be within this many grid spacings
#: of zero (judged on every second grid point); elsewhere only its sign matters to the contour
_BAND_SPACINGS = 6.0


def _tube_blocks(tubes: list[_Tube], lo: np.ndarray, h: float, dims: np.ndarray):
    """Each tube's box of grid indices [i0, i1) per axis: where its distance is evaluated."""
    return [
        (
            np.array([max(0, int(math.floor((t.lo[i] - lo[i]) / h))) for i in range(3)]),
            np.array([min(dims[i], int(math.ceil((t.hi[i] - lo[i]) / h)) + 1) for i in range(3)]),
        )
        for t in tubes
    ]


def _field_at(idx: np.ndarray, lo, h, tubes, blocks, k) -> np.ndarray:
    """The union field at grid points ``idx`` (n, 3) ints: the smooth minimum, tube after
    tube, of each tube's distance where the point lies in that tube's box, ``far`` in none.
    Point by point the same arithmetic as on the whole grid, so the same values."""
    F = np.full(len(idx), tubes[0].far)
    p = lo + h * idx
    for n, (t, (i0, i1)) in enumerate(zip(tubes, blocks)):
        inside = np.nonzero(np.all((idx >= i0) & (idx < i1), axis=1))[0]
        f, _ = t.evaluate(p[inside])
        F[inside] = f if n == 0 else _smin(F[inside], f, k)[0]
    return F


def _grid_field(params: AortaParams, tubes: list[_Tube], rng: np.random.Generator) -> pv.ImageData:
    """The union field on the marching grid, for flying edges.

    Flying edges reads a grid point's value only through its sign, except at the two ends of an
    edge the zero crossing cuts, and there |f| < h. The field is therefore evaluated first on
    every second grid point along each axis; where all eight of the surrounding coarse points
    are at least ``_BAND_SPACINGS`` h from zero (the field is a distance, about 1-Lipschitz, and
    a grid point lies within sqrt(3) h of one of them), it takes its coarse neighbour's sign
    times ``far``; everywhere else it is evaluated exactly. The contour is then that of the
    field evaluated at every point (tests/test_synthetic.py checks it point for point), from a
    third of the evaluations (0.33-0.37 of the grid points on the default cohort's first six).
    """
    h = params.grid_spacing
    lo = np.min([t.lo for t in tubes], axis=0) + rng.uniform(0.0, h, 3)
    hi = np.max([t.hi for t in tubes], axis=0)
    dims = np.ceil((hi - lo) / h).astype(int) + 1
    k = params.blend_radius
    blocks = _tube_blocks(tubes, lo, h, dims)
    far = tubes[0].far

    # every second grid point
    coarse_dims = (dims + 1) // 2
    ci = np.indices(coarse_dims).reshape(3, -1).T * 2
    Fc = _field_at(ci, lo, h, tubes, blocks, k).reshape(tuple(coarse_dims))
    # the smallest |f| at the corners of each coarse cell (the last cell repeats its face)
    near = np.abs(Fc)
    for axis in range(3):
        nxt = np.concatenate([np.take(near, range(1, near.shape[axis]), axis=axis),
                              np.take(near, [-1], axis=axis)], axis=axis)  # fmt: skip
        near = np.minimum(near, nxt)
    # each grid point, its coarse cell (lower corner)
    cell = tuple(np.arange(dims[i]) // 2 for i in range(3))
    band = near[np.ix_(*cell)] < _BAND_SPACINGS * h
    F = np.where(Fc[np.ix_(*cell)] < 0, -far, far)
    fine = np.argwhere(band)
    F[band] = _field_at(fine, lo, h, tubes, blocks, k)
    img = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(h, h, h), origin=tuple(lo))
    img.point_data["f"] = F.ravel(order="F")
    return img


def _project(points: np.ndarray, tubes, k, iterations: int = 6) -> np.ndarray:
    p = points.copy()
    for _ in range(iterations):
        F, G = _union(tubes, p, k, gradient=True)
        gg = np.maximum(np.einsum("ij,ij->i", G, G), 1e-6)
        p = p - (F / gg)[:, None] * G
    return p


# The generator keeps its own small mesh helpers (not ssm_lib.geometry's): it is the independent
# oracle the pipeline is tested against, so it shares no code with what it checks.
def _faces(mesh: pv.PolyData) -> np.ndarray:
    return mesh.faces.reshape(-1, 4)[:, 1:]


def _signed_volume(points: np.ndarray, tri: np.ndarray) -> float:
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _polydata(points: np.ndarray, tri: np.ndarray) -> pv.PolyData:
    faces = np.column_stack([np.full(len(tri), 3, dtype=np.int64), tri.astype(np.int64)]).ravel()
    return pv.PolyData(np.ascontiguousarray(points, dtype=np.float64), faces)


def _largest_clean(mesh: pv.PolyData) -> pv.PolyData:
    mesh = mesh.clean(tolerance=0.0, absolute=True)
    mesh = mesh.connectivity("largest")
    mesh.clear_data()
    mesh = mesh.clean(tolerance=0.0, absolute=True)
    pts = np.asarray(mesh.points, dtype=np.float64)
    tri = _faces(mesh.triangulate())
    # drop degenerate triangles (repeated vertex) that clipping or merging can leave
    ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[ok]
    used = np.unique(tri)
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return _polydata(pts[used], remap[tri])


def _cut_end(mesh: pv.PolyData, center, normal, radius, h) -> pv.PolyData:
    """Remove the part beyond the end plane inside a sphere around the end; exact on the plane."""
    pts = np.asarray(mesh.points, dtype=np.float64).copy()
    R = radius + _EXTENSION + 2.0 * h + 2.0
    rel = pts - center
    sd = rel @ normal
    near = np.linalg.norm(rel, axis=1) < R
    delta = (
        0.2 * h
    )  # move vertices off the plane (along the tube axis) so the cut leaves no slivers
    close = near & (np.abs(sd) < delta)
    pts[close] += ((np.where(sd[close] >= 0, delta, -delta) - sd[close])[:, None]) * normal
    m = _polydata(pts, _faces(mesh))
    rel = pts - center
    m.point_data["h"] = np.maximum(-(rel @ normal), np.linalg.norm(rel, axis=1) - R)
    out = m.clip_scalar(scalars="h", invert=False, value=0.0)
    out = out.extract_surface() if not isinstance(out, pv.PolyData) else out
    out = _largest_clean(out)
    # vtkClipPolyData leaves the cut points ~1e-8 mm off the plane: put them on it exactly
    pts = np.asarray(out.points, dtype=np.float64).copy()
    rel = pts - center
    sd = rel @ normal
    on = (np.abs(sd) < 1e-5) & (np.linalg.norm(rel, axis=1) < R)
    pts[on] -= sd[on][:, None] * normal
    return _polydata(pts, _faces(out))


def _boundary_loops(tri: np.ndarray) -> list[np.ndarray]:
    """Boundary loops as vertex index arrays, oriented as the triangles traverse their edges."""
    e = np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bnd = e[cnt[inv.ravel()] == 1]
    nxt = {int(a): int(b) for a, b in bnd}
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop))
    return loops


def _cap(points: np.ndarray, loop: np.ndarray, center: np.ndarray, h: float, n0: int):
    """Flat cap of a planar loop by concentric rings; returns new points and triangles.

    ``loop`` is ordered as the mesh triangles traverse its edges; the cap triangles traverse them the
    other way, so the orientation stays consistent. New point indices start at ``n0``.
    """
    P = points[loop]
    m = len(loop)
    seg = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    ell = float(seg.mean())
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    perim = cum[-1]
    rad = float(np.linalg.norm(P - center, axis=1).mean())
    spacing = max(
        ell, 0.3 * h
    )  # ring spacing ~ the boundary edge length keeps the triangles near-equilateral
    n_rings = max(1, int(round(rad / (0.87 * spacing))) - 1)
    new_pts, tris = [], []
    outer_idx = list(loop)
    outer_t = cum[:-1] / perim
    nid = n0
    closed = np.vstack([P, P[:1]])
    for j in range(1, n_rings + 1):
        scale = 1.0 - j / (n_rings + 1)
        mj = max(6, int(round(m * scale * ell / spacing)))
        tj = np.arange(mj) / mj
        q = np.column_stack([np.interp(tj * perim, cum, closed[:, i]) for i in range(3)])
        q = center + scale * (q - center)
        idx = list(range(nid, nid + mj))
        nid += mj
        new_pts.append(q)
        tris.extend(_zip_rings(outer_idx, outer_t, idx, tj))
        outer_idx, outer_t = idx, tj
    c_id = nid
    new_pts.append(center[None])
    k = len(outer_idx)
    for i in range(k):
        tris.append((outer_idx[(i + 1) % k], outer_idx[i], c_id))
    return np.vstack(new_pts), np.array(tris, dtype=np.int64)


def _zip_rings(a_idx, a_t, b_idx, b_t):
    """Triangles between an outer ring a (traversed a_i -> a_i+1 by the mesh) and an inner ring b."""
    tris = []
    na, nb = len(a_idx), len(b_idx)
    i = j = 0
    ta = np.append(a_t, 1.0)
    tb = np.append(b_t, 1.0)
    while i < na or j < nb:
        if j >= nb or (i < na and ta[i + 1] <= tb[j + 1]):
            tris.append((a_idx[(i + 1) % na], a_idx[i], b_idx[j % nb]))
            i += 1
        else:
            tris.append((b_idx[j % nb], b_idx[(j + 1) % nb], a_idx[i % na]))
            j += 1
    return tris


def _zero_loops(points: np.ndarray, tri: np.ndarray, g: np.ndarray) -> list[np.ndarray]:
    """Closed loops of the zero contour of the point field g (sign test g < 0 vs g >= 0)."""
    neg = g < 0
    e = np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    cross = neg[e[:, 0]] != neg[e[:, 1]]
    nt = len(tri)
    face_of = np.tile(np.arange(nt), 3)
    ce, cf = np.sort(e[cross], axis=1), face_of[cross]
    keys, inv = np.unique(ce, axis=0, return_inverse=True)
    inv = inv.ravel()
    # each crossing triangle has exactly two crossing edges: link them
    order = np.argsort(cf, kind="stable")
    cf_s, inv_s = cf[order], inv[order]
    adj: dict[int, list[int]] = {}
    for a, b in zip(inv_s[0::2], inv_s[1::2]):
        adj.setdefault(int(a), []).append(int(b))
        adj.setdefault(int(b), []).append(int(a))
    assert np.all(cf_s[0::2] == cf_s[1::2])
    i0, i1 = keys[:, 0], keys[:, 1]
    t = g[i0] / (g[i0] - g[i1])
    xyz = points[i0] + t[:, None] * (points[i1] - points[i0])
    loops, seen = [], set()
    for start in sorted(adj):
        if start in seen or len(adj[start]) != 2:
            continue
        loop, prev, v = [start], -1, start
        seen.add(start)
        closed = False
        while True:
            nbrs = adj[v]
            if len(nbrs) != 2:
                break
            nx = nbrs[0] if nbrs[0] != prev else nbrs[1]
            if nx == start:
                closed = True
                break
            if nx in seen:
                break
            seen.add(nx)
            loop.append(nx)
            prev, v = v, nx
        if closed and len(loop) >= 3:
            loops.append(xyz[np.array(loop)])
    return loops


# ----------------------------------------------------------------------------------------------
# public API


def make_aorta(params: AortaParams | None = None, sample_id: str | None = None) -> SyntheticAorta:
    """Generate one synthetic aorta (mm, RAS) with its ground truth; deterministic for ``params``.

    Raises ValueError (naming the parameter) for parameters that give an invalid geometry.
    """
    params = AortaParams() if params is None else params
    params.validate()
    timing = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    Rw, tubes, centerlines, ends_local, exits, L = _build(params, rng)
    k = params.blend_radius
    h = params.grid_spacing
    img = _grid_field(params, tubes, rng)
    timing["field"] = time.perf_counter() - t0

    surf = img.contour([0.0], scalars="f", method="flying_edges")
    surf = _largest_clean(surf)
    if params.smoothing_iterations > 0:
        surf = surf.smooth_taubin(
            n_iter=params.smoothing_iterations,
            pass_band=0.1,
            normalize_coordinates=True,
            boundary_smoothing=False,
        )
    pts = _project(np.asarray(surf.points, dtype=np.float64), tubes, k)
    tri = _faces(surf)
    if _signed_volume(pts, tri) < 0:
        tri = tri[:, ::-1]
    surf = _polydata(pts, tri)
    timing["surface"] = time.perf_counter() - t0 - timing["field"]

    for _, _, c, nrm, rad in ends_local:
        surf = _cut_end(surf, c, nrm, rad, h)
    pts = np.asarray(surf.points, dtype=np.float64)
    tri = _faces(surf)
    if params.ends == "closed":
        loops = _boundary_loops(tri)
        new_p, new_t = [pts], [tri]
        n0 = len(pts)
        for _, _, c, nrm, _rad in ends_local:
            dist = [
                abs(float(np.mean(pts[lp] @ nrm - c @ nrm)))
                + float(np.linalg.norm(pts[lp].mean(0) - c))
                for lp in loops
            ]
            lp = loops[int(np.argmin(dist))]
            cp, ct = _cap(pts, lp, np.asarray(c, float), h, n0)
            new_p.append(cp)
            new_t.append(ct)
            n0 += len(cp)
        pts, tri = np.vstack(new_p), np.vstack(new_t)
    timing["cut"] = time.perf_counter() - t0 - timing["field"] - timing["surface"]

    # ground truth in the local frame, then everything to world (rigid: distances are kept)
    fvals = {t.name: t.evaluate(pts)[0] for t in tubes}
    names = [t.name for t in tubes]
    labels = np.array([LABELS[n] for n in names], dtype=np.int8)[
        np.argmin(np.vstack([fvals[n] for n in names]), axis=0)
    ]
    ostia_local = []
    if params.variant == "bovine":
        groups = [("BCA+LCCA", ("BCA", "LCCA"))] + [
            (b, (b,)) for b in params.branch_names() if b not in ("BCA", "LCCA")
        ]
    else:
        groups = [(b, (b,)) for b in params.branch_names()]
    for oname, members in groups:
        g = fvals["parent"] - np.min(np.vstack([fvals[b] for b in members]), axis=0)
        loops = _zero_loops(pts, tri, g)
        if not loops:
            raise RuntimeError(
                f"synthetic: no closed ostium contour for {oname} (params {params.to_dict()})"
            )
        target = exits[members[0]][0]
        best = min(loops, key=lambda lp: float(np.linalg.norm(lp.mean(axis=0) - target)))
        ostia_local.append((oname, members, best))

    to_world = lambda p: np.asarray(p) @ Rw.T  # noqa: E731
    mesh = _polydata(to_world(pts), tri)
    cls = {n: (to_world(p), r) for n, (p, r) in centerlines.items()}
    ostia = [Ostium(n, m, to_world(p)) for n, m, p in ostia_local]
    ends = [VesselEnd(n, v, to_world(c), to_world(nrm), float(r)) for n, v, c, nrm, r in ends_local]
    factors = {f: float(getattr(params, f)) for f in COHORT_FACTORS}
    timing["total"] = time.perf_counter() - t0
    return SyntheticAorta(
        mesh=mesh,
        params=params,
        centerlines=cls,
        ostia=ostia,
        ends=ends,
        labels=labels,
        factors=factors,
        sample_id=sample_id,
        timing=timing,
    )


def sample_ids(n: int = 24) -> list[str]:
    """Sample ids of a synthetic cohort: synth_000 ... synth_{n-1:03d}."""
    return [f"synth_{i:03d}" for i in range(n)]


def _orthogonal_scores(
    rng: np.random.Generator, n: int, k: int, indicator: np.ndarray
) -> np.ndarray:
    """n x k scores with zero mean, exactly orthogonal columns, orthogonal to ``indicator`` too."""
    Z = rng.standard_normal((n, k))
    base = [np.ones(n)]
    if indicator.any() and not indicator.all():
        base.append(indicator.astype(float))
    M = np.column_stack(base + [Z])
    Q, _ = np.linalg.qr(M)
    S = Q[:, len(base) :]
    S = S * np.sign(np.sum(S * Z, axis=0))  # keep the drawn scores' signs (QR's sign is arbitrary)
    return S / np.abs(S).max(axis=0)


def cohort_params(
    n: int = 24,
    seed: int = 0,
    ends: str = "open",
    bovine_fraction: float = 0.125,
    jitter: float = 1.0,
    **overrides,
) -> list[AortaParams]:
    """Parameters of a synthetic cohort of ``n`` aortas.

    The factors ``COHORT_FACTORS`` are ``centre + half_range * score`` (``FACTOR_RANGES``), scores in
    [-1, 1], zero mean, exactly uncorrelated with each other and with the bovine indicator.
    ``round(n * bovine_fraction)`` samples, evenly spread (indices ``floor((i + 1/2) n / n_bovine)``),
    are bovine; every sample gets a small seeded jitter (scaled by ``jitter``) on radii, branch
    positions/directions/lengths and the descending length. ``overrides`` set any AortaParams field
    for every sample. Sample i has ``seed = seed * 1000 + i``. With fewer than
    ``len(COHORT_FACTORS) + 2`` aortas the factors cannot be orthogonalised: the cohort is then the
    first ``n`` samples of the 24-aorta cohort.
    """
    if n < 1:
        raise ValueError(f"cohort_params: n={n}; a cohort needs at least one aorta")
    if n < len(COHORT_FACTORS) + 2:
        # Too few to orthogonalise the factors: take the first n of the default-size cohort.
        return cohort_params(24, seed, ends, bovine_fraction, jitter, **overrides)[:n]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2024]))
    nb = int(round(n * bovine_fraction))
    bovine = np.zeros(n, dtype=bool)
    if nb:
        bovine[[int(math.floor((i + 0.5) * n / nb)) for i in range(nb)]] = True
    S = _orthogonal_scores(rng, n, len(COHORT_FACTORS), bovine)
    out = []
    base = AortaParams()
    for i in range(n):
        kw: dict[str, Any] = {}
        for j, f in enumerate(COHORT_FACTORS):
            c, hr = FACTOR_RANGES[f]
            kw[f] = c + hr * float(S[i, j])
        kw["aneurysm_location"] = 0.12
        kw["aneurysm_extent"] = 14.0
        e = rng.standard_normal(16) * jitter
        kw["root_radius"] = base.root_radius + 0.4 * e[0]
        kw["descending_radius"] = base.descending_radius + 0.3 * e[1]
        kw["bca_radius"] = base.bca_radius + 0.2 * e[2]
        kw["lcca_radius"] = base.lcca_radius + 0.15 * e[3]
        kw["lsa_radius"] = base.lsa_radius + 0.15 * e[4]
        kw["bca_position"] = base.bca_position + 0.01 * e[5]
        kw["lcca_position"] = base.lcca_position + 0.01 * e[6]
        kw["lsa_position"] = base.lsa_position + 0.01 * e[7]
        kw["bca_length"] = base.bca_length + 2.0 * e[8]
        kw["lcca_length"] = base.lcca_length + 2.0 * e[9]
        kw["lsa_length"] = base.lsa_length + 2.0 * e[10]
        kw["descending_length"] = base.descending_length + 3.0 * e[11]
        kw["arch_height"] = base.arch_height + 1.0 * e[12]
        kw["bca_direction"] = tuple(
            float(x) for x in np.add(base.bca_direction, [0.04 * e[13], 0.04 * e[14], 0.0])
        )
        kw["lsa_direction"] = tuple(
            float(x) for x in np.add(base.lsa_direction, [0.04 * e[15], 0.0, 0.0])
        )
        kw["variant"] = "bovine" if bovine[i] else "normal"
        kw["ends"] = ends
        kw["seed"] = seed * 1000 + i
        kw.update(overrides)
        out.append(AortaParams(**kw))
    return out


def make_cohort(n: int = 24, seed: int = 0, ends: str = "open", **kwargs) -> list[SyntheticAorta]:
    """Generate the synthetic cohort (ids ``synth_000`` ...); ``kwargs`` go to :func:`cohort_params`."""
    return [
        make_aorta(p, sample_id=sid)
        for p, sid in zip(cohort_params(n, seed, ends, **kwargs), sample_ids(n))
    ]
