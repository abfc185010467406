"""Morphometrics on analytic centerlines: a planar semicircular arch with straight legs, and a
helix (known curvature and torsion)."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.morphometrics import curvature_torsion, loop_area, morphometrics


def _circle(c, normal, r, n=64):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0, 0])
    if np.linalg.norm(u) < 1e-6:
        u = np.cross(normal, [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.asarray(c) + r * (np.outer(np.cos(t), u) + np.outer(np.sin(t), v))


def _arch(R=30.0, leg=60.0, radius=12.0):
    """Up the ascending leg (x = -R), over a semicircle of radius R in the x-z plane, down the
    descending leg (x = +R) twice as long; the inscribed radius 12 mm, 15 mm at the arch top."""
    up = np.column_stack([np.full(61, -R), np.zeros(61), np.linspace(-leg, 0, 61)])
    t = np.linspace(np.pi, 0, 181)[1:-1]
    arc = np.column_stack([R * np.cos(t), np.zeros_like(t), R * np.sin(t)])
    down = np.column_stack([np.full(121, R), np.zeros(121), np.linspace(0, -2 * leg, 121)])
    p = np.vstack([up, arc, down])
    r = np.full(len(p), radius)
    r[61 + 89] = 15.0  # the top of the arch
    return Centerline(p, r, arc_length(p)), R


def test_a_planar_arch_has_its_closed_form_metrics():
    """Semicircle of radius R = 30 mm between straight legs: the arch (between ostia at its two
    ends) has tortuosity pi/2 and the straight legs 1 (1e-3: the polyline's chords); the
    Ou width is 2R and the height R at the level of the proximal end minus the leg (60 mm),
    so H = R + 60; the mean curvature of the whole is R's share (0.5 %: smoothing); torsion 0;
    the ostium spacings are the arcs between the loops and their distances the chords between
    their centres; a loop of radius 4 mm has area
    16 pi (0.5 %); the largest diameter is twice the inscribed radius where it is largest."""
    cl, R = _arch()
    s_bca, s_lcca, s_lsa = 60.0, 60.0 + np.pi * R / 3, 60.0 + np.pi * R
    loops = []
    for name, s in (("BCA", s_bca), ("LCCA", s_lcca), ("LSA", s_lsa)):
        c = np.array([np.interp(s, cl.abscissa, cl.points[:, k]) for k in range(3)])
        out = c / np.linalg.norm(c)  # outward from the arch's centre: it projects on c
        loops.append((name, _circle(c + 10.0 * out, out, 4.0)))
    m = morphometrics(cl, loops, np.array([0, 0, 1.0]), lcca_diameter=8.0)
    assert m["arch_tortuosity"] == pytest.approx(np.pi / 2, rel=2e-3)
    assert m["ascending_tortuosity"] == pytest.approx(1.0, abs=1e-3)
    assert m["descending_tortuosity"] == pytest.approx(1.0, abs=1e-3)
    assert m["arch_width_mm"] == pytest.approx(2 * R, abs=0.5)
    assert m["arch_height_mm"] == pytest.approx(R + 60.0, abs=0.5)
    assert m["bca_lcca_spacing_mm"] == pytest.approx(np.pi * R / 3, abs=1.0)
    assert m["lcca_lsa_spacing_mm"] == pytest.approx(2 * np.pi * R / 3, abs=1.0)
    # the loops' centres lie 10 mm outside the centerline, on a circle of radius R + 10: their
    # straight distances are the chords 2 (R + 10) sin(angle / 2)
    assert m["bca_lcca_distance_mm"] == pytest.approx(2 * (R + 10) * np.sin(np.pi / 6), abs=0.01)
    assert m["lcca_lsa_distance_mm"] == pytest.approx(2 * (R + 10) * np.sin(np.pi / 3), abs=0.01)
    assert m["bca_ostium_area_mm2"] == pytest.approx(16 * np.pi, rel=5e-3)
    assert m["arch_max_diameter_mm"] == pytest.approx(30.0)
    assert m["ascending_max_diameter_mm"] == pytest.approx(24.0)
    assert m["bovine"] == 0.0
    # the BCA's centroid is at height 0 (10 mm out from the ascending's top); the arch's top
    # is R + 15 mm (its radius there) high, so (R + 15) / 8 diameters
    assert m["arch_type_lcca"] == pytest.approx((R + 15.0) / 8.0, abs=0.05)
    assert m["arch_type"] == 3.0
    kappa, tau = curvature_torsion(cl.points)
    assert np.abs(tau).max() < 1e-6


def test_a_helix_has_its_curvature_and_torsion():
    """r(t) = (a cos t, a sin t, b t): curvature a / (a^2 + b^2), torsion b / (a^2 + b^2)
    (2 % after the 5 mm smoothing, on a helix whose pitch is much longer than that)."""
    a, b = 40.0, 10.0
    t = np.linspace(0, 4 * np.pi, 4000)
    p = np.column_stack([a * np.cos(t), a * np.sin(t), b * t])
    kappa, tau = curvature_torsion(p)
    assert np.median(kappa) == pytest.approx(a / (a**2 + b**2), rel=0.02)
    assert np.median(tau) == pytest.approx(b / (a**2 + b**2), rel=0.02)


def test_loop_area_of_an_ellipse():
    """A tilted ellipse of semi-axes 6 and 3 mm: area 18 pi (0.5 %: the 256-gon)."""
    t = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    p = np.column_stack([6 * np.cos(t), 3 * np.sin(t), np.zeros_like(t)])
    rot = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    assert loop_area(p @ rot + 5.0) == pytest.approx(18 * np.pi, rel=5e-3)
