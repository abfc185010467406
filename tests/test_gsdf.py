"""Stage 06 library (ssm_lib.geometry.gsdf): geodesic distance, (xi, eta) membership and GSDF.

The analytic cases use the structured open cylinder of conftest.open_cylinder. Its quads are
planar rectangles (chord c = 2 R sin(pi / n_theta) by dz), so the triangulated cylinder develops
isometrically onto a flat strip of period n_theta * c: the geodesic distance between two points is
exactly the smallest Euclidean distance between their developed positions over the periodic
copies. That is the exactly known answer the exact method must reproduce (to round-off); the
smooth cylinder's unrolled formulas (|z - z0|, r - a) differ from it only by the chord/arc ratio
(1 - 1e-4 here) and by how the loop's vertices approximate the circle, which the tests bound.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import open_cylinder
from matplotlib.path import Path

from ssm_lib.errors import SampleError
from ssm_lib.geometry.geodesics import (
    GeodesicDistance,
    _split_loop_edges,
    _subdivide,
    geodesic_distance,
)
from ssm_lib.geometry.gsdf import (
    gsdf_fields,
    membership,
    negative_regions,
    with_gsdf,
)
from ssm_lib.geometry.ostium import OstiumLoop

R, LENGTH, NT, NZ = 10.0, 60.0, 128, 101  # 12,928 vertices
CHORD = 2 * R * np.sin(np.pi / NT)  # 0.491 mm
DZ = LENGTH / (NZ - 1)  # 0.600 mm
PERIOD = NT * CHORD  # developed circumference, mm
H_MAX = float(np.hypot(CHORD, DZ))  # longest edge (the quads' diagonal), 0.775 mm
A = 6.0  # ostium radius in the developed plane, mm
Z0 = 30.0  # ostium centre height, mm
II = np.tile(np.arange(NT), NZ)  # column of each vertex
JJ = np.repeat(np.arange(NZ), NT)  # row of each vertex
X, Z = II * CHORD, JJ * DZ  # developed coordinates, mm


def _rel(x0: float) -> np.ndarray:
    """Developed x of every vertex relative to x0, wrapped into [-PERIOD/2, PERIOD/2)."""
    return (X - x0 + PERIOD / 2) % PERIOD - PERIOD / 2


def _cylinder():
    """The test cylinder with xi = theta wrapped into [-pi, pi), eta = z / length, patch = 0."""
    m = open_cylinder(R, LENGTH, NT, NZ)
    theta = 2 * np.pi * II / NT
    m.point_data["xi"] = (theta + np.pi) % (2 * np.pi) - np.pi
    m.point_data["eta"] = Z / LENGTH
    m.point_data["patch"] = np.zeros(m.n_points, dtype=np.int8)
    return m


def _faces(mesh) -> np.ndarray:
    return np.asarray(mesh.faces).reshape(-1, 4)[:, 1:]


def _disk(mesh, i0: int, a: float = A, z0: float = Z0):
    """An ostium cut like stage 01 cuts one: the triangles whose three vertices lie within the
    developed circle of radius a around column i0, height z0 form the filled patch; their outer
    boundary (mesh edges, in the faces' orientation) is the loop. Returns (loop, patch ids)."""
    r = np.hypot(_rel(i0 * CHORD), Z - z0)
    f = _faces(mesh)
    fset = f[(r < a)[f].all(axis=1)]
    directed = np.concatenate([fset[:, [0, 1]], fset[:, [1, 2]], fset[:, [2, 0]]])
    have = set(map(tuple, directed.tolist()))
    nxt = {}
    for u, v in directed.tolist():
        if (v, u) not in have:
            assert u not in nxt, "the patch boundary pinches; choose another radius"
            nxt[u] = v
    loop = [min(nxt)]
    while nxt[loop[-1]] != loop[0]:
        loop.append(nxt[loop[-1]])
    assert len(loop) == len(nxt), "the patch boundary is not one loop"
    loop = np.asarray(loop)
    return loop, np.setdiff1d(np.unique(fset), loop)


def _known_distance(loop: np.ndarray, i0: int, samples: int) -> np.ndarray:
    """Exact geodesic distance on the developed strip from the loop's vertices and ``samples``
    evenly spaced points on each of its edges (the edges are straight in the development)."""
    xr, zr = _rel(i0 * CHORD)[loop], Z[loop]
    t = np.arange(samples + 1) / (samples + 1)
    qx = (xr[:, None] + t * (np.roll(xr, -1) - xr)[:, None]).ravel()
    qz = (zr[:, None] + t * (np.roll(zr, -1) - zr)[:, None]).ravel()
    dx = np.abs(_rel(i0 * CHORD)[:, None] - qx[None])
    dx = np.minimum(dx, PERIOD - dx)
    return np.sqrt(dx**2 + (Z[:, None] - qz[None]) ** 2).min(axis=1)


def _with_patch(mesh, patch_ids):
    m = mesh.copy()
    p = np.zeros(m.n_points, dtype=np.int8)
    p[patch_ids] = 1
    m.point_data["patch"] = p
    return m


@pytest.fixture(scope="module")
def cyl():
    return _cylinder()


@pytest.fixture(scope="module")
def disk0(cyl):
    return _disk(cyl, 0)


# --------------------------------------------------------------------------- distance: ring
def test_ring_distance_exact_is_axial_offset(cyl):
    """From a ring of the wall (all vertices at z0 = 30 mm) the geodesic distance is |z - z0|
    (unrolled, the ring is a straight line): exact within 1 %, in fact to round-off."""
    ring = np.flatnonzero(JJ == 50)
    d = geodesic_distance(cyl.points, _faces(cyl), ring, "exact")
    truth = np.abs(Z - Z[ring[0]])
    assert np.all(np.abs(d - truth) <= 0.01 * truth + 1e-9)
    assert np.abs(d - truth).max() < 1e-9


def test_ring_distance_heat_error_is_bounded(cyl):
    """Heat method from the same ring: measured max error 0.008 mm, median 0.004 mm (the problem
    is one-dimensional, so the heat method's smoothing over sqrt(t) ~ one edge only shows as a
    tiny offset). Bound: 0.05 mm, a tenth of the shortest edge, for every vertex; 0 at the ring
    and never negative."""
    ring = np.flatnonzero(JJ == 50)
    d = GeodesicDistance(cyl.points, _faces(cyl), "heat").distance(ring)
    truth = np.abs(Z - Z[ring[0]])
    assert np.abs(d - truth).max() < 0.05
    assert np.all(d[ring] == 0) and d.min() >= 0


# --------------------------------------------------------------------------- distance: small loop
def test_loop_distance_exact_matches_development(cyl, disk0):
    """From a closed loop of 72 vertices around a 6 mm disk, the exact method equals the
    developed-strip distance (the exactly known answer) to 1e-9 mm, with vertex sources only and
    with 3 extra source points per loop edge."""
    loop, _ = disk0
    solver = GeodesicDistance(cyl.points, _faces(cyl), "exact")
    for k in (0, 3):
        d = solver.distance_to_loops([loop], edge_samples=k)
        assert np.abs(d - _known_distance(loop, 0, k)).max() < 1e-9


def test_loop_distance_exact_matches_circle_formula(cyl, disk0):
    """Outside the loop the distance is (unrolled distance to the centre) - a within 1 % plus the
    discretisation of the circle, which is bounded from the loop itself: its vertices lie at radii
    [a_min, a_max] inside a, its chords sag at most s**2 / (8 a_min), and 3 samples per edge leave
    gaps of s / 4, adding at most sqrt(D**2 + (s/8)**2) - D. So
    |d - (r - a)| <= 0.01 (r - a) + (a - a_min) + sag + gap for every vertex outside."""
    loop, _ = disk0
    d = GeodesicDistance(cyl.points, _faces(cyl), "exact").distance_to_loops([loop], 3)
    r = np.hypot(_rel(0.0), Z - Z0)
    rl = r[loop]
    seg = np.hypot(
        np.diff(np.r_[_rel(0.0)[loop], _rel(0.0)[loop[0]]]), np.diff(np.r_[Z[loop], Z[loop[0]]])
    )
    sag = seg.max() ** 2 / (8 * rl.min())
    assert A - rl.min() < H_MAX  # the loop follows the circle to within one edge
    out = r > A
    dist = r[out] - A
    base = dist + (A - rl.min()) + sag
    gap = np.sqrt(base**2 + (seg.max() / 8) ** 2) - base
    err = np.abs(d[out] - dist)
    assert np.all(err <= 0.01 * dist + (A - rl.min()) + sag + gap)
    # and the rigorous bracket it comes from
    assert np.all(d[out] >= r[out] - rl.max() - 1e-9)
    assert np.all(d[out] <= r[out] - rl.min() + sag + gap + 1e-9)


def test_loop_distance_heat_error_is_bounded(cyl, disk0):
    """Heat method from the loop: measured max error 0.92 mm (at the open end z = 0 below the
    loop: the heat method's Neumann boundary pulls the distance down there), 0.48 mm within 10 mm
    of the loop, median 0.14 mm. Bounds: 2 edge lengths (1.55 mm) everywhere, one (0.78 mm)
    within 10 mm: the heat method smooths over sqrt(t) = one mean edge length, so errors of a few
    edge lengths are its known accuracy."""
    loop, _ = disk0
    d = GeodesicDistance(cyl.points, _faces(cyl), "heat").distance_to_loops([loop])
    err = np.abs(d - _known_distance(loop, 0, 0))
    assert err.max() < 2 * H_MAX
    assert err[_known_distance(loop, 0, 0) < 10].max() < H_MAX
    assert np.median(err) < 0.3


@pytest.mark.slow
def test_hybrid_is_exact_in_band_and_close_beyond(cyl, disk0):
    """Hybrid: bit-for-bit the exact result within the band (10 mm here; the proven band it
    reports is at least that), and beyond it the extrapolated fast marching within 0.05 mm
    (measured 0.026 mm max, 0.004 mm median) of the exact distance; without extrapolation within
    0.5 mm."""
    loop, _ = disk0
    exact = GeodesicDistance(cyl.points, _faces(cyl), "exact").distance_to_loops([loop])
    hyb = GeodesicDistance(cyl.points, _faces(cyl), "hybrid", band=10.0)
    d = hyb.distance_to_loops([loop])
    assert hyb.exact_within_ >= 10.0
    band = exact <= hyb.exact_within_
    assert np.array_equal(d[band], exact[band])
    assert np.abs(d - exact).max() < 0.05
    plain = GeodesicDistance(cyl.points, _faces(cyl), "hybrid", band=10.0, extrapolate=False)
    assert np.abs(plain.distance_to_loops([loop]) - exact).max() < 0.5


def test_split_and_subdivision_keep_the_surface(cyl, disk0):
    """The helper meshes are the same surface: same area, original vertices unchanged, and the
    split mesh's new vertices lie on the loop edges."""
    loop, _ = disk0
    pts, tri = np.asarray(cyl.points), _faces(cyl)

    def area(p, t):
        return (
            0.5
            * np.linalg.norm(
                np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), axis=1
            ).sum()
        )

    for p2, t2 in (_subdivide(pts, tri), _split_loop_edges(pts, tri, [loop], 3)[:2]):
        assert np.array_equal(p2[: len(pts)], pts)
        assert area(p2, t2) == pytest.approx(area(pts, tri), rel=1e-12)
    _, _, extra = _split_loop_edges(pts, tri, [loop], 3)
    assert len(extra) == 3 * len(loop)


# --------------------------------------------------------------------------- membership and GSDF
def _fields(mesh, loop, patch, method="exact", **kw):
    m = _with_patch(mesh, patch)
    return gsdf_fields(
        m, [OstiumLoop("cyl", "BCA", loop, np.asarray(m.points)[loop])], method, **kw
    )


def test_sign_right_beyond_one_edge(cyl, disk0):
    """Membership (and so the GSDF's sign) is right for every vertex more than one edge length
    from the true circle: -1 inside, +1 outside; the loop's vertices are 0; the patch cross-check
    finds no disagreement; one negative region."""
    loop, patch = disk0
    f = _fields(cyl, loop, patch)
    r = np.hypot(_rel(0.0), Z - Z0)
    far = np.abs(r - A) > H_MAX
    assert np.all(np.sign(f["gsdf"][far]) == np.where(r[far] < A, -1, 1))
    assert np.all(f["membership"][loop] == 0) and np.all(f["gsdf"][loop] == 0)
    assert np.all(f["membership"][patch] == -1)
    assert f["info"]["disagreements"] == {
        "count": 0,
        "patch_outside": 0,
        "wall_inside": 0,
        "fraction": 0.0,
    }
    assert f["info"]["negative_regions"] == 1
    assert f["membership"].dtype == np.int8
    assert np.array_equal(f["gsdf"], f["membership"] * f["gdf"])


@pytest.mark.parametrize(
    "method", ["exact", "heat", pytest.param("hybrid", marks=pytest.mark.slow)]
)
def test_loop_across_seam_same_as_away_from_it(cyl, disk0, method):
    """The same ostium centred on the seam (theta0 = pi, straddling xi = +-pi) and at theta0 = 0:
    after rotating vertex indices by half a turn, membership is identical and the GSDF agrees to
    1e-6 mm (the meshes are the same up to the rotation)."""
    loop, patch = disk0
    half = NT // 2

    def rot(ids):
        return JJ[ids] * NT + (II[ids] + half) % NT

    assert np.ptp(cyl.point_data["xi"][rot(loop)]) > np.pi  # it really straddles the seam
    f0 = _fields(cyl, loop, patch, method)
    fpi = _fields(cyl, rot(loop), rot(patch), method)
    perm = rot(np.arange(cyl.n_points))
    assert np.array_equal(fpi["membership"][perm], f0["membership"])
    assert np.abs(fpi["gsdf"][perm] - f0["gsdf"]).max() < 1e-6
    assert fpi["info"]["disagreements"]["fraction"] == 0.0


def test_membership_loop_wider_than_two_pi():
    """A closed spiral band that runs 1.2 turns around the vessel (unwrapped xi from -1.2 pi to
    1.2 pi) crosses the seam whatever the shift: a point is inside if it or its copy at xi +- 2 pi
    is in the unwrapped polygon (checked against matplotlib's Path)."""
    u = np.linspace(-1.2 * np.pi, 1.2 * np.pi, 200)
    low = 0.3 + 0.1 * u / (2 * np.pi)
    poly = np.r_[np.c_[u, low], np.c_[u[::-1], low[::-1] + 0.03]]
    rng = np.random.default_rng(0)
    q = np.c_[rng.uniform(-np.pi, np.pi, 20000), rng.uniform(0.15, 0.45, 20000)]
    xi = np.r_[(poly[:, 0] + np.pi) % (2 * np.pi) - np.pi, q[:, 0]]
    eta = np.r_[poly[:, 1], q[:, 1]]
    m = membership(xi, eta, [np.arange(len(poly))])
    path = Path(poly)
    expect = np.zeros(len(q), dtype=bool)
    for c in (-2 * np.pi, 0.0, 2 * np.pi):
        expect |= path.contains_points(np.c_[q[:, 0] + c, q[:, 1]])
    assert expect.sum() > 300  # the test has points inside
    assert np.array_equal(m[len(poly) :] == -1, expect)
    assert np.all(m[: len(poly)] == 0)


def test_membership_refuses_a_loop_around_the_vessel():
    """A ring around the vessel (xi winds 2 pi) does not bound an ostium."""
    xi = np.linspace(-np.pi, np.pi, 50, endpoint=False)
    with pytest.raises(ValueError, match="winds"):
        membership(xi, np.full(50, 0.5), [np.arange(50)])


def test_two_loops_two_regions_and_patch_disagreement_reported(cyl):
    """Two ostia give two negative regions; a few wrong patch flags are counted, not overridden,
    and many raise."""
    la, pa = _disk(cyl, 0, a=4.0, z0=20.0)
    lb, pb = _disk(cyl, 40, a=3.0, z0=40.0)
    m = _with_patch(cyl, np.r_[pa, pb])
    loops = [OstiumLoop("cyl", "BCA", la), OstiumLoop("cyl", "LSA", lb)]
    f = gsdf_fields(m, loops, "heat")
    assert negative_regions(m, f["membership"]) == 2 == f["info"]["n_loops"]
    assert f["info"]["n_inside"] == [len(pa), len(pb)]
    wrong = m.copy()
    p = np.asarray(wrong.point_data["patch"]).copy()
    p[pa[:1]] = 0  # one patch vertex flagged as wall
    wrong.point_data["patch"] = p
    g = gsdf_fields(wrong, loops, "heat", max_disagreement=0.05)
    assert g["info"]["disagreements"]["wall_inside"] == 1 == g["info"]["disagreements"]["count"]
    assert np.array_equal(g["membership"], f["membership"])  # reported, not overridden
    p[pa] = 0
    wrong.point_data["patch"] = p
    with pytest.raises(SampleError, match=r"^cyl: .*disagrees"):
        gsdf_fields(wrong, loops, "heat")


def test_with_gsdf_adds_fields_to_a_copy(cyl, disk0):
    """with_gsdf returns a new mesh carrying gdf, membership and gsdf; the input is unchanged."""
    loop, patch = disk0
    m = _with_patch(cyl, patch)
    f = gsdf_fields(m, [OstiumLoop("cyl", "BCA", loop)], "heat")
    out = with_gsdf(m, f)
    assert "gsdf" not in m.point_data and out is not m
    for name in ("gdf", "membership", "gsdf"):
        assert np.array_equal(out.point_data[name], f[name])


# --------------------------------------------------------------------------- bad input
def _bad_cases(cyl, loop):
    lp = OstiumLoop("s1", "BCA", loop)

    def drop(name):
        m = cyl.copy()
        del m.point_data[name]
        return m

    def nan_field(name):
        m = cyl.copy()
        a = np.asarray(m.point_data[name], dtype=float).copy()
        a[7] = np.nan
        m.point_data[name] = a
        return m

    def nan_point():
        m = cyl.copy()
        m.points[5] = np.nan
        return m

    def disconnected():
        extra = open_cylinder(2.0, 10.0, 12, 6).translate((50, 0, 0), inplace=False)
        for name in ("xi", "eta"):
            extra.point_data[name] = np.zeros(extra.n_points)
        extra.point_data["patch"] = np.zeros(extra.n_points, dtype=np.int8)
        return cyl.copy() + extra

    out_of_range = OstiumLoop("s1", "BCA", np.r_[loop[:-1], cyl.n_points + 3])
    stale = OstiumLoop("s1", "BCA", loop, np.asarray(cyl.points)[loop] + 1.0)
    ring = OstiumLoop("s1", "BCA", np.flatnonzero(JJ == 50))
    return {
        "no loops": (cyl, [], "no ostium loops"),
        "vertex out of range": (cyl, [out_of_range], "out of range"),
        "loop from another mesh": (cyl, [stale], "not the mesh's points"),
        "too short": (cyl, [OstiumLoop("s1", "BCA", loop[:2])], "at least 3"),
        "missing xi": (drop("xi"), [lp], "no point field 'xi'"),
        "missing eta": (drop("eta"), [lp], "no point field 'eta'"),
        "NaN xi": (nan_field("xi"), [lp], "'xi' has 1 NaN"),
        "NaN eta": (nan_field("eta"), [lp], "'eta' has 1 NaN"),
        "NaN point": (nan_point(), [lp], "NaN or infinite coordinates"),
        "unreachable": (disconnected(), [lp], "cannot be reached"),
        "loop around the vessel": (cyl, [ring], "winds"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "no loops",
        "vertex out of range",
        "loop from another mesh",
        "too short",
        "missing xi",
        "missing eta",
        "NaN xi",
        "NaN eta",
        "NaN point",
        "unreachable",
        "loop around the vessel",
    ],
)
def test_bad_input_raises_sample_error(cyl, disk0, case):
    """Each bad input raises SampleError naming the sample ('s1: ...'); the pipeline adds the
    stage when it records it ('[gsdf] s1: ...')."""
    mesh, loops, text = _bad_cases(_with_patch(cyl, disk0[1]), disk0[0])[case]
    with pytest.raises(SampleError, match=r"^s1: ") as info:
        gsdf_fields(mesh, loops, "heat", sample="s1")
    assert text in str(info.value)
    assert info.value.stage == "" and info.value.sample == "s1"
    assert str(info.value.in_stage("gsdf")).startswith("[gsdf] s1: ")


def test_sample_name_defaults_to_the_loops(cyl):
    """Without a sample argument the error names the loops' sample."""
    m = cyl.copy()
    del m.point_data["xi"]
    with pytest.raises(SampleError, match=r"^s9: "):
        gsdf_fields(m, [OstiumLoop("s9", "BCA", np.arange(3))])


def test_solver_rejects_bad_arrays(cyl):
    """The array-level class validates at the entry with ValueError."""
    pts, tri = np.asarray(cyl.points), _faces(cyl)
    with pytest.raises(ValueError, match="method"):
        GeodesicDistance(pts, tri, "dijkstra")
    with pytest.raises(ValueError, match="out of range"):
        GeodesicDistance(pts, tri + len(pts))
    with pytest.raises(ValueError, match="out of range"):
        GeodesicDistance(pts, tri).distance([len(pts)])
    with pytest.raises(ValueError, match="no source"):
        GeodesicDistance(pts, tri).distance([])
