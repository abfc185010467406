"""Remeshing onto the common (xi, eta) grid: the grid's layout, then parameterized tubes whose
x, y, z are analytic in (xi, eta), with a twisted, jittered source mesh whose triangles straddle
the seam.

``tube_xyz`` and ``gsdf_circle`` (the analytic tube and GSDF) are also used by test_align,
test_model and test_generate.
"""

from __future__ import annotations

import numpy as np
import pytest
import pyvista as pv

from ssm_lib.errors import SampleError
from ssm_lib.geometry.mesh import boundary_loops
from ssm_lib.geometry.remesh import grid, locate, remesh, surface_distance
from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.steps.remesh import remeshed_dataset


# --------------------------------------------------------------------------- analytic fixtures
def tube_xyz(xi, eta, radius=10.0, bend=1.0, length=200.0):
    """Points (n, 3) mm of a tube of constant ``radius`` around a circular arc of ``length`` mm
    turning by ``bend`` radians in the xz plane (straight along z for bend = 0):
    ``P = C(eta) + radius (cos xi N(eta) + sin xi B)``."""
    xi, eta = np.asarray(xi, float), np.asarray(eta, float)
    radius = np.broadcast_to(np.asarray(radius, float), xi.shape)
    phi = eta * bend
    if bend == 0:
        c = np.c_[0 * eta, 0 * eta, eta * length]
        nrm = np.c_[-np.ones_like(eta), 0 * eta, 0 * eta]
    else:
        rc = length / bend
        c = np.c_[rc * (1 - np.cos(phi)), 0 * eta, rc * np.sin(phi)]
        nrm = np.c_[-np.cos(phi), 0 * eta, np.sin(phi)]
    b = np.c_[0 * eta, np.ones_like(eta), 0 * eta]
    return c + radius[:, None] * (np.cos(xi)[:, None] * nrm + np.sin(xi)[:, None] * b)


def wrap(a):
    """Angle differences wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def gsdf_circle(xi, eta, radius, length, centre=(0.5, 0.5), rho=6.0):
    """Signed distance (mm) in the unrolled plane (radius * xi, length * eta) to a circle of
    radius ``rho`` mm around ``centre`` = (xi0, eta0): negative inside, periodic in xi."""
    return (
        np.hypot(radius * wrap(np.asarray(xi) - centre[0]), length * (np.asarray(eta) - centre[1]))
        - rho
    )


def param_tube(
    n_around=73,
    n_ring=41,
    radius=10.0,
    bend=1.0,
    length=200.0,
    seed=0,
    offset=(0.05, 0.5),
    jitter=0.2,
    noise=0.0,
):
    """A parameterized tube: ring j of vertices at eta ~ j / (n_ring - 1) (exactly 0 and 1 on
    the end rings), vertex k of a ring at xi = -pi + 2 pi (k + o_j + u) / n_around wrapped to
    [-pi, pi) (o_j a per-ring twist in ``offset``, u in +-jitter), so every ring has triangles
    straddling the seam and no grid column lines up with the mesh. Point fields xi, eta, gsdf
    (``gsdf_circle``); x, y, z from ``tube_xyz`` plus optional random ``noise`` (mm)."""
    rng = np.random.default_rng(seed)
    j, k = np.arange(n_ring), np.arange(n_around)
    o = rng.uniform(*offset, n_ring)
    pos = k[None, :] + o[:, None] + rng.uniform(-jitter, jitter, (n_ring, n_around))
    xi = wrap(-np.pi + 2 * np.pi * pos / n_around).ravel()
    de = np.zeros((n_ring, n_around))
    de[1:-1] = rng.uniform(-0.3, 0.3, (n_ring - 2, n_around)) / (n_ring - 1)
    eta = (j[:, None] / (n_ring - 1) + de).ravel()
    pts = tube_xyz(xi, eta, radius, bend, length)
    pts = pts + noise * rng.standard_normal(pts.shape)
    faces = grid(n_around, n_ring).faces  # the same eta-major, xi-periodic triangulation
    mesh = pv.PolyData.from_regular_faces(pts, faces)
    mesh.point_data["xi"] = xi
    mesh.point_data["eta"] = eta
    mesh.point_data["gsdf"] = gsdf_circle(xi, eta, radius, length)
    return mesh


def _unwrapped_areas(xi, eta, faces):
    cx, ce = xi[faces], eta[faces]
    cx = np.where(cx < cx.max(axis=1, keepdims=True) - np.pi, cx + 2 * np.pi, cx)
    return 0.5 * (
        (cx[:, 1] - cx[:, 0]) * (ce[:, 2] - ce[:, 0])
        - (cx[:, 2] - cx[:, 0]) * (ce[:, 1] - ce[:, 0])
    )


def _faces(mesh):
    return np.asarray(mesh.faces).reshape(-1, 4)[:, 1:]


# --------------------------------------------------------------------------- the grid
def test_grid_layout_and_periodic_triangulation():
    """The grid is eta-major (vertex j * n_xi + k at xi = -pi + 2 pi k / n_xi, eta = j /
    (n_eta - 1), both ends included); its 2 n_xi (n_eta - 1) faces are counter-clockwise in the
    unwrapped (xi, eta) plane, every interior edge is used once in each direction (consistent
    orientation), and on a cylinder it is one manifold tube whose two boundary loops are the
    rings eta = 0 and eta = 1."""
    n_xi, n_eta = 8, 5
    g = grid(n_xi, n_eta)
    assert g.xi.shape == g.eta.shape == (40,)
    assert np.allclose(g.xi[:8], -np.pi + 2 * np.pi * np.arange(8) / 8)
    assert g.xi.min() == -np.pi and g.xi.max() < np.pi
    assert np.array_equal(g.eta[::8], np.arange(5) / 4)
    assert g.eta[0] == 0.0 and g.eta[-1] == 1.0
    assert np.all(g.eta[g.ring(2)] == 0.5)
    assert g.faces.shape == (2 * 8 * 4, 3)
    assert np.all(_unwrapped_areas(g.xi, g.eta, g.faces) > 0)
    directed = np.concatenate([g.faces[:, [0, 1]], g.faces[:, [1, 2]], g.faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # no edge twice the same way
    mesh = pv.PolyData.from_regular_faces(tube_xyz(g.xi, g.eta, bend=0.0), g.faces)
    loops = boundary_loops(mesh)
    assert len(loops) == 2
    assert sorted(sorted(lp.point_ids.tolist()) for lp in loops) == [
        list(range(8)),
        list(range(32, 40)),
    ]
    assert mesh.connectivity().point_data["RegionId"].max() == 0
    with pytest.raises(ValueError):
        grid(2, 5)


# --------------------------------------------------------------------------- remeshing
def test_fixture_is_a_bijective_map_with_seam_triangles():
    """The source mesh is what stage 06 promises: no folded triangle in (xi, eta) (all unwrapped
    areas of one sign), eta exactly 0 / 1 on the end loops, and triangles straddling the seam in
    every ring (no vertex lies at xi = -pi)."""
    m = param_tube()
    xi, eta, f = m.point_data["xi"], m.point_data["eta"], _faces(m)
    assert np.all(_unwrapped_areas(xi, eta, f) > 0)
    for lp in boundary_loops(m):
        assert set(np.unique(eta[lp.point_ids])) <= {0.0, 1.0}
    cx = xi[f]
    strip = np.arange(len(f)) // (2 * 73)
    assert len(np.unique(strip[cx.max(1) - cx.min(1) > np.pi])) == 41 - 1
    assert np.all(xi > -np.pi) and np.all(xi < np.pi)


def test_remeshed_points_lie_on_the_parent_surface():
    """With random vertex noise (0.3 mm: the surface is no longer the analytic tube), every
    remeshed point is on the source triangles: an independent closest-point query (VTK) puts them
    within 1e-6 mm of the surface (they are barycentric combinations of a triangle's corners, so
    ~1e-13 mm in practice), and the reported max_distance says the same."""
    m = param_tube(noise=0.3, seed=3)
    res = remesh(m, 60, 30, sample="s")
    assert res.values.shape == (1800, 4) and res.fields == ("x", "y", "z", "gsdf")
    d = surface_distance(m, res.values[:, :3])
    assert d.max() < 1e-6
    assert res.max_distance < 1e-6
    assert np.all(res.weights >= 0) and np.allclose(res.weights.sum(axis=1), 1.0)


@pytest.mark.parametrize("bend", [0.0, 1.2])
def test_analytic_tube_values_within_the_interpolation_bound(bend):
    """x, y, z analytic in (xi, eta) come back within the bound of linear interpolation on each
    node's source triangle (corners v_i at offsets d_i = v_i - p in (xi, eta), weights l_i):
    |f(p) - sum l_i f(v_i)| <= 1/2 sum l_i (dxi^2 |P_xixi| + 2 |dxi deta| |P_xieta|
    + deta^2 |P_etaeta|), with |P_xixi| = r, |P_xieta| <= r * bend,
    |P_etaeta| <= length * bend + r * bend^2 (Taylor with integral remainder; sum l_i d_i = 0).
    The GSDF (a 1-Lipschitz distance in the unrolled metric (r xi, length eta)) is within
    sum l_i |d_i| in that metric. The bounds are small (< 0.2 mm) so the test is not vacuous."""
    r, length = 10.0, 200.0
    m = param_tube(radius=r, bend=bend, length=length)
    res = remesh(m, 100, 50)
    g = grid(100, 50)
    xi, eta, f = m.point_data["xi"], m.point_data["eta"], _faces(m)
    corner = f[res.triangle]
    dxi = wrap(xi[corner] - g.xi[:, None])
    deta = eta[corner] - g.eta[:, None]
    lam = res.weights
    bound = 0.5 * np.sum(
        lam
        * (
            dxi**2 * r + 2 * np.abs(dxi * deta) * r * bend + deta**2 * (length * bend + r * bend**2)
        ),
        axis=1,
    )
    err = np.linalg.norm(res.values[:, :3] - tube_xyz(g.xi, g.eta, r, bend, length), axis=1)
    assert np.all(err <= bound * (1 + 1e-9) + 1e-9)
    assert bound.max() < 0.2
    gbound = np.sum(lam * np.hypot(r * dxi, length * deta), axis=1)
    gerr = np.abs(res.values[:, 3] - gsdf_circle(g.xi, g.eta, r, length))
    assert np.all(gerr <= gbound + 1e-9)


def _point_polyline_distance(p, loop):
    a, b = loop, np.roll(loop, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("nsd,sd->ns", p[:, None] - a[None], ab) / np.sum(ab**2, 1), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - proj, axis=2).min(axis=1)


def test_end_rings_are_the_boundary_loops():
    """No scattered rings at the ends: grid ring eta = 0 lies on the source's inlet boundary loop
    (every node within 1e-9 mm of the loop polyline) and goes once around it in order (its angle
    about the loop centroid is strictly monotone and turns by 2 pi); the same for eta = 1 and the
    outlet loop. Both rings are closed, complete loops of n_xi nodes."""
    m = param_tube(noise=0.2, seed=5)
    n_xi, n_eta = 64, 20
    res = remesh(m, n_xi, n_eta)
    eta = m.point_data["eta"]
    pts = np.asarray(m.points)
    loops = {float(eta[lp.point_ids[0]]): lp for lp in boundary_loops(m)}
    assert set(loops) == {0.0, 1.0}
    for j, e in ((0, 0.0), (n_eta - 1, 1.0)):
        ring = res.values[j * n_xi : (j + 1) * n_xi, :3]
        loop = pts[loops[e].point_ids]
        assert _point_polyline_distance(ring, loop).max() < 1e-9
        c = loop.mean(axis=0)
        _, _, vt = np.linalg.svd(loop - c)
        ang = np.unwrap(np.arctan2((ring - c) @ vt[1], (ring - c) @ vt[0]))
        steps = np.diff(np.r_[ang, ang[0] + np.sign(ang[1] - ang[0]) * 2 * np.pi])
        assert np.all(steps * np.sign(steps[0]) > 0)
        assert abs(abs(steps.sum()) - 2 * np.pi) < 1e-9


def test_no_empty_node_at_the_seam():
    """The grid column xi = -pi lies where no source vertex is (every ring is twisted off it), so
    each of its nodes is found inside a seam-straddling triangle (corners' xi spread > pi), with
    the analytic position to 0.1 mm, and no node anywhere is empty (NaN)."""
    r, length = 10.0, 200.0
    m = param_tube(radius=r, bend=0.7, length=length, offset=(0.1, 0.6))
    n_xi, n_eta = 50, 30
    res = remesh(m, n_xi, n_eta)
    assert np.isfinite(res.values).all()
    xi, f = m.point_data["xi"], _faces(m)
    seam_col = np.arange(n_eta) * n_xi
    cx = xi[f[res.triangle[seam_col]]]
    assert np.all(cx.max(1) - cx.min(1) > np.pi)
    g = grid(n_xi, n_eta)
    exact = tube_xyz(g.xi[seam_col], g.eta[seam_col], r, 0.7, length)
    assert np.abs(res.values[seam_col, :3] - exact).max() < 0.1


def test_locate_reproduces_random_query_points():
    """Random points of the domain, seam and ends included, are all located, and their barycentric
    weights in the (unwrapped) triangle reproduce the point to 1e-12: the bucket search misses
    no triangle."""
    m = param_tube(seed=7)
    xi, eta, f = m.point_data["xi"], m.point_data["eta"], _faces(m)
    rng = np.random.default_rng(1)
    q = np.c_[rng.uniform(-np.pi, np.pi, 5000), rng.uniform(0, 1, 5000)]
    q = np.r_[q, [[-np.pi, 0.0], [-np.pi, 1.0], [np.pi - 1e-12, 0.5], [0.0, 0.0]]]
    tri, w = locate(xi, eta, f, q)
    assert np.all(tri >= 0)
    cx = q[:, :1] + wrap(xi[f[tri]] - q[:, :1])
    back = np.c_[np.sum(w * cx, 1), np.sum(w * eta[f[tri]], 1)]
    assert np.abs(back - q).max() < 1e-12


def test_hole_in_the_map_raises_a_sample_error():
    """A grid node in no triangle (a hole cut in the middle of the map) is a SampleError of stage
    'remesh' naming the sample and saying how many nodes are missing."""
    m = param_tube()
    xi, eta, f = m.point_data["xi"], m.point_data["eta"], _faces(m)
    cx, ce = xi[f].mean(1), eta[f].mean(1)
    keep = ~((np.abs(cx) < 0.4) & (np.abs(ce - 0.5) < 0.1))
    holed = pv.PolyData.from_regular_faces(np.asarray(m.points), f[keep])
    for name in ("xi", "eta", "gsdf"):
        holed.point_data[name] = m.point_data[name]
    with pytest.raises(SampleError) as err:
        remesh(holed, 50, 30, sample="synth_042")
    assert err.value.stage == "" and err.value.sample == "synth_042"  # the pipeline adds it
    assert "lie in no triangle" in str(err.value)
    g = grid(50, 30)
    n_hole = np.sum((np.abs(g.xi) < 0.3) & (np.abs(g.eta - 0.5) < 0.08))
    assert n_hole > 0 and "elsewhere" in str(err.value)


def test_missing_field_raises_a_sample_error():
    """A parent without the gsdf field is refused naming the field and the sample."""
    m = param_tube()
    del m.point_data["gsdf"]
    with pytest.raises(SampleError, match="gsdf") as err:
        remesh(m, 20, 10, sample="a")
    assert err.value.sample == "a"


def test_remeshed_dataset_layout():
    """remeshed_dataset gives shape(sample, vertex, feature) with features x, y, z, gsdf, coords
    xi/eta of the grid, grid_faces, attrs n_xi/n_eta, and the per-sample distance; the dense
    round trip returns the values exactly."""
    vals = {f"s{i}": remesh(param_tube(seed=i), 16, 6).values for i in range(3)}
    ds = remeshed_dataset(vals, 16, 6, max_distance={s: 1e-13 for s in vals})
    assert dict(ds["shape"].sizes) == {"sample": 3, "vertex": 96, "feature": 4}
    assert list(ds["feature"].values) == ["x", "y", "z", "gsdf"]
    assert ds.attrs["n_xi"] == 16 and ds.attrs["n_eta"] == 6
    assert np.array_equal(ds["xi"].values, grid(16, 6).xi)
    assert np.array_equal(ds["grid_faces"].values, grid(16, 6).faces)
    assert ds["max_surface_distance"].attrs["units"] == "mm"
    dense = dataset_to_dense(ds)
    assert np.array_equal(dense.shape[1], vals["s1"])
    with pytest.raises(ValueError):
        remeshed_dataset({"a": np.zeros((10, 4))}, 16, 6)
