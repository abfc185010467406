"""The (xi, eta) map against closed forms (cylinder, torus section) and its guarantees."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.errors import SampleError
from ssm_lib.geometry.branches import map_loop, unwrap_loop_xi
from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.mesh import faces_array
from ssm_lib.geometry.parameterize import (
    flipped_triangles,
    parameterize,
    rotation_minimizing_frames,
)
from ssm_lib.geometry.scale import scale_factors, scale_mesh


def tube(bend_radius, radius, extent, n_along=120, n_around=96, noise=0.0):
    """A structured tube (mm) and its closed-form coordinates: a cylinder along +y when
    ``bend_radius`` is None (extent = length), else a torus section in the xy-plane (extent =
    angle). Returns (mesh, centerline, along fraction (n,), angle about the tube (n,))."""
    import pyvista as pv

    a = np.linspace(0.0, extent, n_along)
    t = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    A, T = np.meshgrid(a, t, indexing="ij")
    if bend_radius is None:
        x = np.stack([radius * np.cos(T), A, radius * np.sin(T)], -1)
        q = np.linspace(0.0, extent, 300)
        c = np.column_stack([np.zeros_like(q), q, np.zeros_like(q)])
    else:
        rr = bend_radius + radius * np.cos(T)
        x = np.stack([rr * np.cos(A), rr * np.sin(A), radius * np.sin(T)], -1)
        q = np.linspace(0.0, extent, 600)
        c = np.column_stack([bend_radius * np.cos(q), bend_radius * np.sin(q), np.zeros_like(q)])
    pts = x.reshape(-1, 3)
    if noise:
        pts = pts + np.random.default_rng(0).normal(scale=noise, size=pts.shape)
    i, j = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    p0 = (i * n_around + j).ravel()
    p1 = (i * n_around + (j + 1) % n_around).ravel()
    f = np.vstack([np.column_stack([p0, p1, p1 + n_around]),
                   np.column_stack([p0, p1 + n_around, p0 + n_around])])
    mesh = pv.PolyData(pts, np.column_stack([np.full(len(f), 3), f]).ravel())
    return mesh, Centerline(c, np.full(len(c), radius), arc_length(c)), (A / extent).ravel(), \
        T.ravel()


def wrap(a):
    return np.angle(np.exp(1j * a))


def test_cylinder_is_exact():
    """On a cylinder, eta is the axial fraction and xi the angle about the axis (-pi on the
    reference direction, +x here, increasing right-handed about the flow +y): exact to 1e-9."""
    mesh, cl, frac, theta = tube(None, 12.0, 80.0)
    p = parameterize(mesh, cl, reference=np.array([1.0, 0.0, 0.0]), sample="cyl")
    assert p.flipped == 0
    assert np.abs(p.eta - frac).max() < 1e-9
    # right-handed about +y starting at +x: the angle measured from +x towards +y x +x = -z
    expected = wrap(-theta - np.pi)
    assert np.abs(wrap(p.xi - expected)).max() < 1e-9
    assert p.xi.min() >= -np.pi and p.xi.max() < np.pi


def test_torus_section_matches_closed_form():
    """On a torus section (bend radius 30 mm, tube radius 12 mm: an arch as tight as a real one)
    eta is the bend angle over the section's angle and xi the tube angle, measured from the inner
    side (which faces the outlet: xi = -pi there). The weighted harmonic map reproduces both up
    to discretisation (measured: eta 7e-4, xi 1e-3 rad at 120 x 96 vertices)."""
    mesh, cl, frac, theta = tube(30.0, 12.0, 0.9 * np.pi)
    p = parameterize(mesh, cl, cl.points[-1], sample="torus")
    assert p.flipped == 0
    assert np.abs(p.eta - frac).max() < 2e-3
    # theta = pi is the inner side (towards the torus axis), where the outlet lies: xi = -pi;
    # the flow runs +phi, right-handed about it from the inner side is decreasing theta
    err = wrap(p.xi - wrap(np.pi - theta - np.pi))
    assert np.abs(err).max() < 5e-3
    assert abs(p.length - 30.0 * 0.9 * np.pi) < 0.05


def test_projection_folds_where_the_harmonic_map_does_not():
    """A wall that bulges towards the centre of the bend (a tight inner arch, tube radius 0.8 of
    the bend radius, with noise) misleads a nearest-centerline projection; the harmonic map
    still has no folded triangle."""
    from ssm_lib.geometry.parameterize import _Projector, reference_direction

    mesh, cl, _, _ = tube(15.0, 12.0, 0.9 * np.pi, noise=0.3)
    proj = _Projector(cl, reference_direction(cl, cl.points[-1]))
    s, th, _, _ = proj.project(np.asarray(mesh.points))
    folded = flipped_triangles(faces_array(mesh), th, s / proj.length)
    p = parameterize(mesh, cl, cl.points[-1], sample="tight")
    assert folded.sum() > 0
    assert p.flipped == 0


def test_flipped_triangles_counts_a_fold():
    """One triangle mirrored in the plane is counted, the rest are not; xi differences across
    the seam are taken modulo 2 pi."""
    faces = np.array([[0, 1, 2], [1, 3, 2], [3, 4, 2]])
    xi = np.array([3.0, -3.1, 3.0, -3.0, -2.5])  # vertices 1, 3, 4 lie across the seam
    eta = np.array([0.0, 0.0, 1.0, 1.0, 0.5])
    flips = flipped_triangles(faces, xi, eta)
    assert flips.tolist() == [False, False, True]


def test_rmf_does_not_twist():
    """Along a planar curve the rotation-minimising normal stays in the plane (no twist)."""
    q = np.linspace(0, np.pi, 200)
    pts = np.column_stack([np.cos(q), np.sin(q), np.zeros_like(q)]) * 30
    _, u, _ = rotation_minimizing_frames(pts, np.array([-1.0, 0.0, 0.0]))
    assert np.abs(u[:, 2]).max() < 1e-9


def test_a_parent_with_a_hole_is_refused():
    """A parent that still has ostium holes (more than 2 open boundaries) fails with a message that
    names the sample."""
    mesh, cl, _, _ = tube(None, 12.0, 80.0)
    holed = mesh.remove_cells(np.arange(4000, 4010))
    with pytest.raises(SampleError,
                       match=r"^s1: the parent has \d+ open boundaries, not 2"):
        parameterize(holed, cl, reference=np.array([1.0, 0.0, 0.0]), sample="s1")


def test_branch_loop_is_mapped_and_oriented():
    """A loop given clockwise, with points a little off the vertices, is mapped to the nearest
    vertices and turned counter-clockwise in (xi, eta); one across the seam unwraps."""
    mesh, cl, _, _ = tube(None, 12.0, 80.0)
    p = parameterize(mesh, cl, reference=np.array([1.0, 0.0, 0.0]), sample="cyl")
    pts = np.asarray(mesh.points)
    for centre in (0.0, np.pi - 0.05):  # away from the seam, across it
        ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        want_xi, want_eta = centre + 0.3 * np.cos(ang), 0.5 - 0.08 * np.sin(ang)  # clockwise
        k = [np.argmin(np.abs(wrap(p.xi - x)) + np.abs(p.eta - e)) for x, e in
             zip(want_xi, want_eta, strict=True)]
        ids, d = map_loop("cyl", "BCA", pts[k] + 0.01, mesh, p.xi, p.eta)
        assert d.max() < 0.05
        u, v = unwrap_loop_xi(p.xi[ids]), p.eta[ids]
        assert 0.5 * np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v) > 0
        assert np.ptp(u) < 1.0  # no 2 pi jump inside the loop


def test_scaling_brings_every_length_to_the_mean():
    """Factors make each length the cohort mean (or the given length); a mesh scales about the
    origin given."""
    f, target = scale_factors({"a": 300.0, "b": 200.0})
    assert target == 250.0 and f["a"] * 300 == pytest.approx(250) and f["b"] == 1.25
    f, target = scale_factors({"a": 300.0}, length_mm=150.0)
    assert f["a"] == 0.5
    mesh, _, _, _ = tube(None, 12.0, 80.0)
    out = scale_mesh(mesh, 2.0, np.zeros(3))
    assert np.allclose(out.points, 2 * np.asarray(mesh.points))
