"""Refined centerlines: closed-form cases (a cylinder, a torus section), then the synthetic
cohort's true centerline."""

from __future__ import annotations

import numpy as np
import pytest
import pyvista as pv
from conftest import open_cylinder
from scipy.spatial import cKDTree

from ssm_lib import synthetic as S
from ssm_lib.geometry.centerline import parent_centerline, refine_centerline, resample
from ssm_lib.pipeline.steps.ingest import ingest_surface


def torus_section(major=50.0, minor=10.0, angle=np.pi, n_phi=240, n_theta=72):
    """An open bent tube: the part of a torus (core circle of radius ``major`` in the xy plane,
    tube radius ``minor``) between phi = 0 and ``angle``."""
    phi = np.linspace(0, angle, n_phi)
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    P, T = np.meshgrid(phi, th, indexing="ij")
    rr = major + minor * np.cos(T)
    pts = np.c_[(rr * np.cos(P)).ravel(), (rr * np.sin(P)).ravel(), (minor * np.sin(T)).ravel()]
    faces = []
    for i in range(n_phi - 1):
        for j in range(n_theta):
            a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
            faces += [[3, a, b, b + n_theta], [3, a, b + n_theta, a + n_theta]]
    return pv.PolyData(pts, np.asarray(faces).ravel())


@pytest.mark.slow
def test_cylinder_centerline_is_its_axis():
    """From a zigzag path (+-3 mm off the axis) between the two loop centres, the refined
    centerline of an R = 10 mm cylinder lies on the axis (within 0.05 mm: the polygonal section's
    centroid is exact for a regular 96-gon) and its radius is R within 1 % (the inscribed radius
    of a 96-gon is R cos(pi/96))."""
    cyl = open_cylinder()
    z = np.linspace(0, 200, 101)
    path = np.c_[3.0 * np.sign(np.sin(z)), np.zeros_like(z), z]
    cl = refine_centerline(
        cyl,
        path,
        start=(np.zeros(3), np.array([0, 0, -1.0]), 10.0),
        end=(np.array([0, 0, 200.0]), np.array([0, 0, 1.0]), 10.0),
    )
    assert np.abs(cl.points[:, :2]).max() < 0.05
    assert cl.abscissa[-1] == pytest.approx(200.0, abs=0.1)
    assert np.allclose(cl.radius, 10.0, rtol=0.01)


def test_torus_section_centerline_is_the_core_circle():
    """For a bent tube (torus section, core radius 50 mm, tube radius 10 mm) from a path 4 mm off
    the core, the refined centerline lies on the core circle within 0.05 mm on average and
    0.3 mm everywhere (near each open end the centerline follows the end's straight axis for
    half a radius, which leaves the circle by at most 5^2 / (2 * 50) = 0.25 mm), and is
    pi * 50 mm long within 0.5 %."""
    tor = torus_section()
    phi = np.linspace(0, np.pi, 60)
    path = np.c_[54 * np.cos(phi), 54 * np.sin(phi), np.zeros_like(phi)]  # 4 mm off the core
    start = (np.array([50.0, 0, 0]), np.array([0, -1.0, 0]), 10.0)
    end = (np.array([-50.0, 0, 0]), np.array([0, -1.0, 0]), 10.0)
    cl = refine_centerline(tor, path, start=start, end=end)
    off_core = np.hypot(np.hypot(cl.points[:, 0], cl.points[:, 1]) - 50.0, cl.points[:, 2])
    assert off_core.mean() < 0.05 and off_core.max() < 0.3
    assert cl.abscissa[-1] == pytest.approx(np.pi * 50.0, rel=0.005)


@pytest.mark.parametrize(
    "params",
    [
        S.AortaParams(),
        S.AortaParams(variant="bovine", ends="closed"),
        S.AortaParams(aneurysm_location=0.12, aneurysm_amplitude=8.0, aneurysm_extent=14.0),
    ],
    ids=["normal_open", "bovine_closed", "aneurysm_open"],
)
@pytest.mark.slow
def test_parent_centerline_matches_the_true_one(params):
    """On synthetic aortas the refined parent centerline is within 0.3 mm of the true one on
    average (the target for stage 01 is 1 mm; measured 0.05-0.07) and within 1.5 mm everywhere
    (measured 0.33: at the ostia, where sections run into a branch, the correction of the
    neighbouring sections is carried over); its inscribed radius is within 0.2 mm of the true
    tube radius for half of the points."""
    truth = S.make_aorta(params, "x")
    cl = parent_centerline(ingest_surface(truth.mesh, "x").aorta)
    true_pts, true_r = truth.centerlines["parent"]
    d, _ = cKDTree(resample(true_pts, 0.2)).query(cl.points)
    assert d.mean() < 0.3 and d.max() < 1.5
    _, j = cKDTree(true_pts).query(cl.points)
    assert np.median(np.abs(cl.radius - true_r[j])) < 0.2
