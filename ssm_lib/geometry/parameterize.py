"""(xi, eta) parameterization of a parent vessel: a weighted harmonic map onto the periodic strip.

eta is the abscissa along the parent centerline from the root, normalised to [0, 1]; xi in
[-pi, pi) is the angle around the centerline in a rotation-minimising frame (RMF), -pi on the
reference direction and increasing clockwise when looking downstream (a right-handed turn about
the flow direction). The reference direction at the root points at the descending aorta (the
outlet's centre, projected on the root's cross-section): an anatomical landmark that means the
same place in every sample whatever the scanner frame; transported along the centerline by the
RMF it runs along the inner curvature of the arch, away from the head vessels, so no ostium sits
on the seam.

Projecting each vertex on its nearest centerline point gives those coordinates directly, but it
folds where the wall is closer to another part of the centerline (the inner side of the arch) and
at oblique ends. Here they are instead the solutions of two Laplace problems on the surface,
with Dirichlet data on the two end loops only (eta = 0 on the inlet loop, 1 on the outlet loop;
xi = the RMF angle of the loop's vertices) and a 2 pi jump of xi across the seam. The conductivity
of each triangle is chosen so that, on any tube around a centerline (a canal surface: metric
``h^2 ds^2 + r^2 dtheta^2`` with ``h = 1 - kappa r cos theta`` in the RMF), the exact answers are
harmonic: ``h / r`` for eta (then ``s`` solves it) and ``r / h`` for xi (then ``theta`` does), with
``h`` and ``r`` taken from the projection, which only weights the problem and cannot fold it.
On a cylinder the answer is exact; on a torus section it is exact up to discretisation. A
harmonic map of a cylinder with monotone boundary data does not fold; the fraction of triangles
that do (reversed orientation in the plane) is measured and reported, and it must be 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from ssm_lib.errors import SampleError
from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.mesh import boundary_loops, faces_array

TWO_PI = 2.0 * np.pi
REPAIR_RINGS = (3, 6, 12, 24)  # sizes of the local repairs tried in turn (see parameterize)


@dataclass
class Parameterization:
    """(xi, eta) per vertex of a parent surface, with what was checked.

    ``xi`` (n,) in [-pi, pi); ``eta`` (n,) in [0, 1]; ``flipped`` the number of triangles whose
    orientation in the (xi, eta) plane is reversed or degenerate; ``flipped_fraction`` that over
    the triangle count; ``length`` the centerline length (mm) that eta = 1 stands for.
    """

    xi: np.ndarray
    eta: np.ndarray
    flipped: int
    flipped_fraction: float
    length: float
    seam_edges: int
    repaired: int = 0  # vertices solved again with one common weight to undo folds

    def summary(self) -> dict:
        return {
            "flipped": self.flipped,
            "flipped_fraction": self.flipped_fraction,
            "length_mm": round(self.length, 3),
            "seam_edges": self.seam_edges,
            "repaired": self.repaired,
        }


# ------------------------------------------------------------------------- frames
def rotation_minimizing_frames(points: np.ndarray, u0: np.ndarray | None = None):
    """Tangents, normals and binormals (each (n, 3)) of a rotation-minimising frame along a
    polyline by the double-reflection method (Wang et al. 2008). ``u0`` sets the first normal
    (projected perpendicular to the first tangent)."""
    p = np.asarray(points, float)
    d = np.gradient(p, axis=0)
    t = d / np.linalg.norm(d, axis=1)[:, None]
    if u0 is None:
        u0 = np.eye(3)[np.argmin(np.abs(t[0]))]
    u = np.asarray(u0, float) - np.dot(u0, t[0]) * t[0]
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("the reference direction is parallel to the centerline's first tangent")
    frames = np.empty_like(p)
    frames[0] = u / np.linalg.norm(u)
    for i in range(len(p) - 1):
        v1 = p[i + 1] - p[i]
        c1 = v1 @ v1
        if c1 < 1e-18:
            frames[i + 1] = frames[i]
            continue
        r_l = frames[i] - (2.0 / c1) * (v1 @ frames[i]) * v1
        t_l = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - t_l
        c2 = v2 @ v2
        r = r_l - (2.0 / c2) * (v2 @ r_l) * v2 if c2 > 1e-18 else r_l
        r -= (r @ t[i + 1]) * t[i + 1]
        frames[i + 1] = r / np.linalg.norm(r)
    return t, frames, np.cross(t, frames)


class _Projector:
    """Nearest point of a finely resampled centerline, with its frame and curvature vector."""

    def __init__(self, cl: Centerline, u0: np.ndarray, step: float = 0.25):
        s = cl.abscissa
        q = np.append(np.arange(0.0, s[-1], step), s[-1])
        self.s = q
        self.points = np.column_stack([np.interp(q, s, cl.points[:, k]) for k in range(3)])
        self.t, self.u, self.v = rotation_minimizing_frames(self.points, u0)
        self.kappa = np.gradient(self.t, q, axis=0)  # curvature vector dT/ds (1/mm)
        self.tree = cKDTree(self.points)
        self.length = float(q[-1])

    def project(self, x: np.ndarray):
        """(abscissa (n,), RMF angle theta (n,) in (-pi, pi], offset (n, 3), index (n,))."""
        _, i = self.tree.query(x)
        d = x - self.points[i]
        d -= np.sum(d * self.t[i], axis=1)[:, None] * self.t[i]
        theta = np.arctan2(np.sum(d * self.v[i], axis=1), np.sum(d * self.u[i], axis=1))
        return self.s[i], theta, d, i


def reference_direction(cl: Centerline, outlet_center: np.ndarray) -> np.ndarray | None:
    """At the root: the direction to the descending aorta's end, perpendicular to the root's
    tangent (the landmark xi = -pi means in every sample); ``None`` when the outlet lies on the
    root's axis (a straight tube has no such landmark)."""
    t0 = cl.points[min(3, len(cl.points) - 1)] - cl.points[0]
    t0 /= np.linalg.norm(t0)
    u = np.asarray(outlet_center, float) - cl.points[0]
    u -= (u @ t0) * t0
    n = np.linalg.norm(u)
    return u / n if n > 1e-6 * max(cl.abscissa[-1], 1.0) else None


# ------------------------------------------------------------------------- operators
def _cotan_weights(points: np.ndarray, faces: np.ndarray, sigma: np.ndarray):
    """Edge list (m, 2) and the symmetric weight of each edge: the cotangent weights with each
    triangle's contribution times its conductivity ``sigma`` (n_faces,). Negative weights (obtuse
    triangles) are clipped to a small positive value, which keeps the discrete maximum principle
    (a Tutte-type embedding cannot fold)."""
    w_all, e_all = [], []
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        a = points[i] - points[o]
        b = points[j] - points[o]
        cot = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-15)
        e_all.append(np.column_stack([i, j]))
        w_all.append(0.5 * cot * sigma)
    e = np.sort(np.vstack(e_all), axis=1)
    w = np.concatenate(w_all)
    key = e[:, 0].astype(np.int64) * len(points) + e[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    wsum = np.bincount(inv, weights=w)
    edges = np.column_stack([uniq // len(points), uniq % len(points)])
    floor = 1e-3 * np.abs(wsum).mean()
    return edges, np.maximum(wsum, floor)


def _solve_dirichlet(
    n: int,
    edges: np.ndarray,
    w: np.ndarray,
    fixed: np.ndarray,
    values: np.ndarray,
    jump: np.ndarray | None = None,
) -> np.ndarray:
    """Minimise sum_e w_e (u_j - u_i - jump_e)^2 with u[fixed] = values (edges (i, j))."""
    i, j = edges[:, 0], edges[:, 1]
    lap = sparse.coo_matrix(
        (
            np.concatenate([-w, -w, w, w]),
            (np.concatenate([i, j, i, j]), np.concatenate([j, i, i, j])),
        ),
        shape=(n, n),
    ).tocsr()
    rhs = np.zeros(n)
    if jump is not None:  # the gradient of the energy's jump term
        np.add.at(rhs, i, -w * jump)
        np.add.at(rhs, j, w * jump)
    free = np.ones(n, bool)
    free[fixed] = False
    u = np.zeros(n)
    u[fixed] = values
    rhs = rhs - lap[:, fixed] @ values
    u[free] = spsolve(lap[free][:, free].tocsc(), rhs[free])
    return u


def flipped_triangles(faces: np.ndarray, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Boolean (n_faces,): the triangles whose orientation in the (xi, eta) plane differs from
    the majority's, or whose area there is zero. xi differences are taken modulo 2 pi."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    dxb = np.angle(np.exp(1j * (xi[b] - xi[a])))
    dxc = np.angle(np.exp(1j * (xi[c] - xi[a])))
    area = dxb * (eta[c] - eta[a]) - dxc * (eta[b] - eta[a])
    sign = np.sign(np.sum(np.sign(area)))
    return (np.sign(area) != sign) | (np.abs(area) < 1e-14)


# ------------------------------------------------------------------------- the map
def _loop_angles(pts: np.ndarray, ids: np.ndarray, theta: np.ndarray, sample: str) -> np.ndarray:
    """xi data on an end loop: its arc length around the loop as an angle (so the data is
    monotone even where noise makes the projected angle step back), turned to agree with the
    projected RMF angle ``theta`` on average, and given on the branch of each vertex's own
    ``theta`` (the seam's jumps were taken from ``theta``)."""
    steps = np.angle(np.exp(1j * np.diff(theta[np.append(ids, ids[0])])))
    wind = steps.sum() / TWO_PI
    if abs(abs(wind) - 1.0) > 1e-6:
        raise SampleError(
            sample,
            f"an end loop winds {wind:.2f} times around the centerline",
            "check the parent centerline reaches both ends",
        )
    seg = np.linalg.norm(np.diff(pts[np.append(ids, ids[0])], axis=0), axis=1)
    u = np.sign(wind) * TWO_PI * np.concatenate([[0.0], np.cumsum(seg[:-1])]) / seg.sum()
    u += np.angle(np.mean(np.exp(1j * (theta[ids] - u))))
    return theta[ids] + np.angle(np.exp(1j * (u - theta[ids])))


def parameterize(
    mesh,
    centerline: Centerline,
    outlet_center: np.ndarray | None = None,
    sample: str = "",
    reference: np.ndarray | None = None,
) -> Parameterization:
    """The (xi, eta) map of a parent surface (a topological cylinder, holes filled) in mm.

    ``centerline`` runs from the root inlet to the outlet; ``outlet_center`` is the descending
    end's centre (it sets the reference direction); ``reference`` gives that direction at the
    root instead (for a straight tube, which has no landmark). Raises :class:`SampleError` when the surface
    is not a cylinder with one loop at each end of the centerline.
    """
    pts = np.asarray(mesh.points, float)
    faces = faces_array(mesh)
    loops = boundary_loops(mesh)
    if len(loops) != 2:
        raise SampleError(
            sample,
            f"the parent has {len(loops)} open boundaries, not 2 (inlet and outlet)",
            "fill the ostium holes first (stage parent)",
        )
    start, end = centerline.points[0], centerline.points[-1]
    d0 = [min(np.linalg.norm(lp.center - start), np.linalg.norm(lp.center - end)) for lp in loops]
    inlet, outlet = sorted(loops, key=lambda lp: np.linalg.norm(lp.center - start))
    if max(d0) > 0.5 * max(lp.radius for lp in loops) + 2.0:
        raise SampleError(
            sample,
            "the parent's open ends are not at the ends of its centerline",
            "check the inlet and outlet found by the cohort stage",
        )
    u0 = (
        reference
        if reference is not None
        else (None if outlet_center is None else reference_direction(centerline, outlet_center))
    )
    if u0 is None:
        raise SampleError(
            sample,
            "no reference direction for xi: the outlet lies on the root's axis",
            "give the reference direction explicitly",
        )
    proj = _Projector(centerline, u0)

    # Conductivities per triangle from the projection of its centroid (weights only).
    _, _, d_c, i_c = proj.project(pts[faces].mean(axis=1))
    r = np.maximum(np.linalg.norm(d_c, axis=1), 1e-3)
    h = np.clip(1.0 - np.sum(proj.kappa[i_c] * d_c, axis=1), 0.2, 5.0)

    ids_in, ids_out = np.asarray(inlet.point_ids), np.asarray(outlet.point_ids)
    fixed = np.concatenate([ids_in, ids_out])

    # xi: the projected RMF angle gives the seam (edges across which it wraps) and the data on
    # the end loops; the interior is harmonic with a 2 pi jump across the seam.
    _, theta, _, _ = proj.project(pts)
    edges, _ = _cotan_weights(pts, faces, np.ones(len(faces)))
    dtheta = theta[edges[:, 1]] - theta[edges[:, 0]]
    jump = TWO_PI * np.round((dtheta - np.angle(np.exp(1j * dtheta))) / TWO_PI)
    xi_data = np.concatenate(
        [_loop_angles(pts, np.asarray(lp.point_ids), theta, sample) for lp in (inlet, outlet)]
    )
    eta_data = np.concatenate([np.zeros(len(ids_in)), np.ones(len(ids_out))])
    # The canal-surface conductivities make the closed forms exact, but eta and xi then solve
    # different problems, which can fold a few triangles where the wall is far from a tube (a
    # filled hole's patch, a tight bend, needle triangles). There the map is repaired locally:
    # the triangles around the folds are solved again with Tutte's uniform weights for both
    # coordinates (a convex-combination map, which does not fold), the rest held fixed; the
    # region grows until no fold is left. Only if that fails is the whole map made so.
    _, w_eta = _cotan_weights(pts, faces, h / r)
    _, w_xi = _cotan_weights(pts, faces, r / h)
    eta = _solve_dirichlet(len(pts), edges, w_eta, fixed, eta_data)
    xi_lift = _solve_dirichlet(len(pts), edges, w_xi, fixed, xi_data, jump=jump)
    flips = flipped_triangles(faces, xi_lift, eta)
    repaired = 0
    if flips.any():
        # One positive weight for both coordinates: the (clamped) cotangent weights first,
        # which follow the geometry, then Tutte's uniform ones, which never get huge.
        _, w_cot = _cotan_weights(pts, faces, np.ones(len(faces)))
        for w_one in (w_cot, np.ones(len(edges))):
            for rings in REPAIR_RINGS:
                region = _rings(len(pts), faces, faces[flips].ravel(), rings)
                region[fixed] = False
                held = np.flatnonzero(~region)
                eta_r = _solve_dirichlet(len(pts), edges, w_one, held, eta[held])
                xi_r = _solve_dirichlet(len(pts), edges, w_one, held, xi_lift[held], jump=jump)
                if not flipped_triangles(faces, xi_r, eta_r).any():
                    eta, xi_lift, repaired = eta_r, xi_r, int(region.sum())
                    break
            else:  # no local repair worked: this weight everywhere
                eta_g = _solve_dirichlet(len(pts), edges, w_one, fixed, eta_data)
                xi_g = _solve_dirichlet(len(pts), edges, w_one, fixed, xi_data, jump=jump)
                if not flipped_triangles(faces, xi_g, eta_g).any():
                    eta, xi_lift, repaired = eta_g, xi_g, len(pts)
                    break
                continue
            break
        flips = flipped_triangles(faces, xi_lift, eta)
    xi = np.mod(xi_lift, TWO_PI) - np.pi  # theta = 0 (the reference) is xi = -pi
    xi[xi >= np.pi] -= TWO_PI  # np.mod may round up to 2 pi
    return Parameterization(
        xi,
        np.clip(eta, 0.0, 1.0),
        int(flips.sum()),
        float(flips.mean()),
        proj.length,
        int(np.count_nonzero(jump)),
        repaired,
    )


def _rings(n: int, faces: np.ndarray, seeds: np.ndarray, rings: int) -> np.ndarray:
    """Boolean (n,): the vertices within ``rings`` edges of ``seeds``."""
    from scipy.sparse import coo_matrix

    e = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()
    mask = np.zeros(n, bool)
    mask[seeds] = True
    for _ in range(rings):
        mask |= (adj @ mask.astype(float)) > 0
    return mask


def centerline_length(cl: Centerline) -> float:
    """Length (mm) of a centerline."""
    return float(arc_length(np.asarray(cl.points))[-1])


# ------------------------------------------------------------------------- stage 02
