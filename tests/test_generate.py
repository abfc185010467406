"""Shapes as meshes: ostium contours (GSDF zero level sets) on the periodic grid, their Hausdorff
distance, the plausibility check on tubes built by hand, and generation from a model."""

from __future__ import annotations

import numpy as np
import pytest
from test_model import factor_cohort
from test_remesh import gsdf_circle, tube_xyz, wrap

from ssm_lib.geometry.remesh import grid
from ssm_lib.shape.generate import (
    check_plausible,
    contour_hausdorff,
    generate_shapes,
    self_intersections,
    shape_mesh,
    zero_level_set,
)
from ssm_lib.shape.model import ShapeModel

N_XI, N_ETA = 64, 40


def tube_values(radius=10.0, bend=1.0, length=200.0, n_xi=N_XI, n_eta=N_ETA, **circle):
    """Grid values (v, 4) of an analytic tube with its GSDF circle (``gsdf_circle``)."""
    g = grid(n_xi, n_eta)
    r0 = radius if np.isscalar(radius) else 10.0
    return np.c_[
        tube_xyz(g.xi, g.eta, radius, bend, length), gsdf_circle(g.xi, g.eta, r0, length, **circle)
    ]


def _polylines(poly):
    lines, out, i = np.asarray(poly.lines), [], 0
    while i < len(lines):
        out.append(lines[i + 1 : i + 1 + lines[i]])
        i += lines[i] + 1
    return out


def test_shape_mesh_carries_the_gsdf():
    """shape_mesh gives the grid's vertices (mm) and faces with the GSDF as a point field."""
    v = tube_values()
    m = shape_mesh(v, grid(N_XI, N_ETA).faces)
    assert m.n_points == N_XI * N_ETA and m.n_cells == 2 * N_XI * (N_ETA - 1)
    assert np.array_equal(m.points, v[:, :3]) and np.array_equal(m.point_data["gsdf"], v[:, 3])
    with pytest.raises(ValueError):
        shape_mesh(v[:, :2], grid(N_XI, N_ETA).faces)


@pytest.mark.parametrize("xi0", [0.5, np.pi - 0.05])
def test_ostium_contour_is_the_circle(xi0):
    """On a straight cylinder (developable: unrolling is exact) with the GSDF of a circle of
    radius rho = 6 mm, the zero level set is one closed polyline, also when the circle straddles
    the seam (xi0 = pi - 0.05); each contour point's unrolled distance to the centre is rho
    within h^2 / (4 (rho - h)) (h the longest grid edge: twice the bound h^2 / (8 (rho - h)) of
    linear interpolation of a distance function along an edge, for the chord-vs-arc offset), and
    the contour's length is 2 pi rho within 2 %."""
    r, length, rho = 10.0, 60.0, 6.0
    v = tube_values(r, 0.0, length, centre=(xi0, 0.5), rho=rho)
    mesh = shape_mesh(v, grid(N_XI, N_ETA).faces)
    con = zero_level_set(mesh)
    lines = _polylines(con)
    assert len(lines) == 1 and lines[0][0] == lines[0][-1]  # one closed loop
    p = np.asarray(con.points)
    xi, eta = np.arctan2(p[:, 1], -p[:, 0]), p[:, 2] / length  # tube_xyz: N = -x, B = +y
    d = np.hypot(r * wrap(xi - xi0), length * (eta - 0.5))
    h = np.hypot(2 * np.pi * r / N_XI, length / (N_ETA - 1))
    assert np.abs(d - rho).max() <= h**2 / (4 * (rho - h))
    seg = p[lines[0][1:]] - p[lines[0][:-1]]
    assert np.linalg.norm(seg, axis=1).sum() == pytest.approx(2 * np.pi * rho, rel=0.02)


def test_two_ostia_two_contours_and_none():
    """Two separate circles give two closed polylines; a GSDF without a sign change gives an
    empty contour."""
    g = grid(N_XI, N_ETA)
    v = tube_values()
    v[:, 3] = np.minimum(
        gsdf_circle(g.xi, g.eta, 10.0, 200.0, centre=(0.0, 0.3)),
        gsdf_circle(g.xi, g.eta, 10.0, 200.0, centre=(2.0, 0.7)),
    )
    con = zero_level_set(shape_mesh(v, g.faces))
    lines = _polylines(con)
    assert len(lines) == 2 and all(ln[0] == ln[-1] for ln in lines)
    v[:, 3] = 5.0
    assert zero_level_set(shape_mesh(v, g.faces)).n_points == 0


def test_contour_hausdorff():
    """Between concentric circles of radius 6 and 6.4 mm (fine polylines) the Hausdorff distance
    is 0.4 mm within step / 2 plus the polygon's sagitta; 0 for two empty sets, inf for one."""
    import pyvista as pv

    def circle(rr, n=400):
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts = np.c_[rr * np.cos(t), rr * np.sin(t), 0 * t]
        return pv.PolyData(pts, lines=np.r_[n + 1, np.arange(n), 0])

    d = contour_hausdorff(circle(6.0), circle(6.4), step=0.01)
    sag = 6.4 * (1 - np.cos(np.pi / 400))
    assert abs(d - 0.4) <= 0.005 + sag
    assert contour_hausdorff(pv.PolyData(), pv.PolyData()) == 0.0
    assert contour_hausdorff(circle(6.0), pv.PolyData()) == np.inf


def test_self_intersections_of_triangle_pairs():
    """Two triangles crossing each other are found; parallel ones, and neighbours that share a
    vertex, are not."""
    pts = np.array(
        [
            [0, 0, 0],
            [2, 0, 0],
            [0, 2, 0],  # in z = 0
            [0.5, 0.5, -1],
            [0.5, 0.5, 1],
            [1.5, 1.5, 0.2],  # pierces the first
            [0, 0, 1],
            [2, 0, 1],
            [0, 2, 1],  # parallel, above
            [2, 0, 0],
            [3, 0, 0],
            [2, 1, 1],
        ],
        dtype=float,
    )  # shares (2, 0, 0) by value
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [1, 10, 11]])
    hits = self_intersections(pts, faces)
    assert hits.tolist() == [[0, 1]]


@pytest.mark.parametrize("bend", [0.0, 1.0, np.pi, 1.8 * np.pi])
def test_analytic_tubes_are_plausible(bend):
    """Straight and bent tubes (up to 1.8 pi, bend radius well above the tube radius) have no
    problem."""
    v = tube_values(10.0, bend, 300.0)
    assert check_plausible(shape_mesh(v, grid(N_XI, N_ETA).faces), N_XI, N_ETA) == []


def test_negative_radius_is_flagged():
    """A tube whose radius goes through zero to negative over a band of eta (the rings there are
    flipped through the axis) is flagged as a negative radius at the band's edges."""
    g = grid(N_XI, N_ETA)
    rad = 10.0 * (1 - 2 * np.exp(-(((g.eta - 0.5) / 0.1) ** 2)))
    v = tube_values(rad, 1.0, 200.0)
    problems = check_plausible(shape_mesh(v, g.faces), N_XI, N_ETA)
    assert any(p.startswith("negative radius") for p in problems), problems


def test_zero_radius_is_flagged():
    """A ring collapsed onto its centroid is a zero radius (and no other ring is named)."""
    v = tube_values()
    j = 20
    ring = slice(j * N_XI, (j + 1) * N_XI)
    v[ring, :3] = v[ring, :3].mean(axis=0)
    problems = check_plausible(
        shape_mesh(v, grid(N_XI, N_ETA).faces), N_XI, N_ETA, triangle_test=False
    )
    assert any(p.startswith("zero radius at ring 20 ") for p in problems), problems


def test_self_intersections_are_flagged():
    """Built by hand: (a) a bend tighter than the tube (bend radius 7 mm < radius 10 mm) folds
    the inner wall back through the bend's axis: consecutive rings cross; (b) a ring with one point
    pushed through the opposite wall crosses itself; (c) a tube coiled by 2.3 pi around a 30 mm
    bend radius meets its own start: only the global triangle test sees it (the rings are fine
    locally)."""
    faces = grid(N_XI, N_ETA).faces
    tight = check_plausible(shape_mesh(tube_values(10.0, 1.0, 7.0), faces), N_XI, N_ETA)
    assert any("next ring: they cross" in p for p in tight), tight

    v = tube_values()
    j, k = 20, 10
    ring = slice(j * N_XI, (j + 1) * N_XI)
    c = v[ring, :3].mean(axis=0)
    v[j * N_XI + k, :3] = c - 1.5 * (v[j * N_XI + k, :3] - c)
    pinched = check_plausible(shape_mesh(v, faces), N_XI, N_ETA)
    assert any(p.startswith("self-intersection at ring 20 ") for p in pinched), pinched

    coil = shape_mesh(
        tube_values(10.0, 2.3 * np.pi, 30.0 * 2.3 * np.pi, n_eta=80), grid(N_XI, 80).faces
    )
    problems = check_plausible(coil, N_XI, 80)
    assert len(problems) == 1 and "pairs of triangles intersect" in problems[0], problems
    assert check_plausible(coil, N_XI, 80, triangle_test=False) == []


def test_generate_shapes_from_a_model():
    """generate_shapes returns one (mesh with gsdf, contours, problems) per weight row: the mean
    shape of a tube cohort is plausible and has its ostium contour; weights past 3 sd warn."""
    x, _ = factor_cohort(10)
    m = ShapeModel().fit(x)
    out = generate_shapes(m, [[0.0, 0.0], [1.0, -1.0]], n_xi=24, n_eta=16)
    assert len(out) == 2
    mesh, contours, problems = out[0]
    assert problems == []
    assert np.abs(mesh.points - m.mean_[:, :3]).max() < 1e-12
    assert np.array_equal(mesh.point_data["gsdf"], m.mean_[:, 3])
    assert contours.n_points > 0 and len(_polylines(contours)) == 1
    with pytest.warns(UserWarning, match="standard deviations"):
        generate_shapes(m, [[4.0]], n_xi=24, n_eta=16)


def test_the_mean_along_each_mode_is_written_once(tmp_path):
    """generate_along_modes at -1, 0 and +1 sd along two modes: the two 0 sd shapes are the mean,
    computed and written once; the second's files are the first's (one file, two names: a
    second copy would add nothing), its record has the same checks, and every other shape is a
    file of its own."""
    import os

    import pyvista as pv

    from ssm_lib.pipeline.steps.generate import generate_along_modes

    x, _ = factor_cohort(10)
    m = ShapeModel().fit(x)
    g = grid(24, 16)
    ds = m.to_dataset([f"s{i}" for i in range(10)], g.xi, g.eta, g.faces, {"n_xi": 24, "n_eta": 16})
    out = generate_along_modes(m, ds, 2, [-1.0, 0.0, 1.0], tmp_path)
    names = [r["name"] for r in out]
    assert names == [
        "pc1_-1p0sd",
        "pc1_+0p0sd",
        "pc1_+1p0sd",
        "pc2_-1p0sd",
        "pc2_+0p0sd",
        "pc2_+1p0sd",
    ]
    shapes = tmp_path / "shapes"
    for suffix in ("", "_ostia"):
        a, b = shapes / f"pc1_+0p0sd{suffix}.vtp", shapes / f"pc2_+0p0sd{suffix}.vtp"
        assert a.read_bytes() == b.read_bytes()
        assert os.path.samefile(a, b)  # linked: one file on disk
    assert out[1]["problems"] == out[4]["problems"] and out[1]["plausible"] == out[4]["plausible"]
    inodes = {os.stat(shapes / f"{n}.vtp").st_ino for n in names}
    assert len(inodes) == 5  # the six names, the mean once
    mean = pv.read(shapes / "pc2_+0p0sd.vtp")
    np.testing.assert_allclose(mean.points, m.mean_[:, :3], atol=1e-4)  # float32 files
