"""Parent extraction on the synthetic cohort (against its ground truth) and on a real mesh."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ssm_lib import synthetic as S
from ssm_lib.geometry.centerline import resample
from ssm_lib.geometry.mesh import (
    boundary_loops,
    component_sizes,
    edge_face_counts,
    faces_array,
)
from ssm_lib.geometry.parent import extract_parent
from ssm_lib.pipeline.steps.ingest import ingest_file, ingest_surface

# every test cuts the branches off a synthetic or real aorta (seconds to a minute each)
pytestmark = pytest.mark.slow

CASES = {
    "normal_open": S.AortaParams(),
    "bovine_closed": S.AortaParams(variant="bovine", ends="closed"),
    "four_branch_open": S.AortaParams(variant="four_branch"),
}
EXPECTED = {
    "normal_open": ["BCA", "LCCA", "LSA"],
    "bovine_closed": ["BCA+LCCA", "LSA"],
    "four_branch_open": ["BCA", "LCCA", "ARCH3", "LSA"],
}


@pytest.fixture(scope="module", params=list(CASES))
def extracted(request):
    truth = S.make_aorta(CASES[request.param], request.param)
    return request.param, truth, extract_parent(ingest_surface(truth.mesh, "x").aorta, "x")


def _true_wall_distance(truth, points):
    """| |p - c| - r | to the true parent tube (centerline c with radius r, by arc length)."""
    c, r = truth.centerlines["parent"]
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    dense = resample(c, 0.2)
    sd = np.r_[0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    d, j = cKDTree(dense).query(points)
    return np.abs(d - np.interp(sd[j], s, r))


def test_one_hole_per_ostium_named_in_order(extracted):
    """Each true ostium becomes one hole, named by its arch branch in order along the arch; the
    parent with holes has 2 + n_ostia boundary loops, the filled parent is one manifold component
    with only the inlet and outlet open."""
    case, truth, par = extracted
    assert [lp.branch for lp in par.loops] == EXPECTED[case]
    assert len(boundary_loops(par.with_holes)) == 2 + len(truth.ostia)
    assert len(boundary_loops(par.filled)) == 2
    assert edge_face_counts(faces_array(par.filled))[1].max() == 2
    assert len(component_sizes(par.filled)) == 1


def test_ostium_loops_lie_on_the_true_ostia(extracted):
    """Each ostium loop is within 1.5 mm (mean distance of its points) of the true ostium curve
    (the issue's target; measured 0.1-0.4 mm: both use the tube bisector, ours with refined
    centerlines and radii)."""
    case, truth, par = extracted
    for lp in par.loops:
        pts = par.with_holes.points[lp.vertices]
        gt = min(truth.ostia, key=lambda o: np.linalg.norm(o.points.mean(0) - pts.mean(0)))
        d, _ = cKDTree(resample(np.vstack([gt.points, gt.points[:1]]), 0.1)).query(pts)
        assert d.mean() < 1.5, (lp.branch, d.mean())


def test_filled_patch_continues_the_true_parent_wall(extracted):
    """Every point added to fill the holes lies within 1 mm of the true parent tube (measured:
    at most 0.65 mm), i.e. the patch continues the parent wall rather than capping it flat."""
    case, truth, par = extracted
    new = par.filled.points[par.with_holes.n_points :]
    assert len(new) > 0
    assert _true_wall_distance(truth, new).max() < 1.0


@pytest.mark.real
def test_real_prepared_mesh_gets_a_parent(real_data):
    """On the author's prepared open mesh of saitta 0001 the branches come off: the holes are the
    BCA (trunk of the right subclavian and carotid) and LCCA ostia, which touch and make one
    hole, and the LSA; the filled parent is one manifold component with two open ends."""
    res = ingest_file(real_data / "saitta_vmp" / "saitta_0001_prepped_open_ras.vtp")
    par = extract_parent(res.aorta, res.sample)
    assert [lp.branch for lp in par.loops] == ["BCA+LCCA", "LSA"]
    assert len(boundary_loops(par.filled)) == 2
    assert edge_face_counts(faces_array(par.filled))[1].max() == 2
    assert len(component_sizes(par.filled)) == 1


def test_parameterization_of_the_synthetic_parents_does_not_fold(extracted):
    """The filled parent of every variant (normal, bovine, four branches) gets an (xi, eta) map
    with no folded triangle; the ostia sit in order along eta on the outer side of the arch,
    away from the seam (xi = -pi runs along the inner curvature)."""
    from ssm_lib.geometry.parameterize import parameterize

    case, truth, par = extracted
    outlet = next(e for e in truth.ends if e.name == "outlet")
    p = parameterize(par.filled, par.centerline, outlet.center, case)
    assert p.flipped == 0
    eta = [p.eta[lp.vertices].mean() for lp in par.loops]
    assert eta == sorted(eta)
    for lp in par.loops:
        assert np.abs(p.xi[lp.vertices]).max() < np.pi / 2


def test_a_users_own_parent_is_checked_and_recorded(tmp_path):
    """The manual route: a user's parent and parent-with-holes meshes (here written from an
    automatic extraction) are read, checked and recorded: the holes become named loops in order
    along the arch and the patch flags the filled part; a missing file is a clear error."""
    from ssm_lib.errors import SampleError
    from ssm_lib.pipeline.steps.parent import parent_job

    truth = S.make_aorta(S.AortaParams(), "u1")
    aorta = ingest_surface(truth.mesh, "u1").aorta
    par = extract_parent(aorta, "u1")
    par.filled.save(tmp_path / "u1_parent.vtp")
    par.with_holes.save(tmp_path / "u1_parent_with_holes.vtp")
    mine, _ = parent_job(("u1", aorta, str(tmp_path), "native", (0.0, 0.0)))
    assert [lp.branch for lp in mine.loops] == ["BCA", "LCCA", "LSA"]
    assert "user-given" in mine.notes[0]
    assert int(mine.patch.sum()) == par.filled.n_points - par.with_holes.n_points  # the fill
    with pytest.raises(SampleError, match=r"^u2: no user parent meshes"):
        parent_job(("u2", aorta, str(tmp_path), "native", (0.0, 0.0)))


@pytest.mark.real
def test_vmtk_centerlines_option_gives_the_same_parent(real_data):
    """With `centerlines=vmtk` the medial paths come from vmtkCenterlines (profile-id seeding,
    run in a child process so a crash or a VMTK error fails one sample): on the author's
    prepared mesh the same ostia come off and the parent centerline lies within 1.5 mm (mean)
    of the native one."""
    from ssm_lib.geometry.parent import with_vmtk_paths

    res = ingest_file(real_data / "saitta_vmp" / "saitta_0001_prepped_open_ras.vtp")
    native = extract_parent(res.aorta, res.sample)
    par = extract_parent(with_vmtk_paths(res.aorta, res.sample), res.sample)
    assert [lp.branch for lp in par.loops] == [lp.branch for lp in native.loops]
    d, _ = cKDTree(resample(native.centerline.points, 0.1)).query(par.centerline.points[5:-5])
    assert d.mean() < 1.5


def _plane_distance(points, origin, normal):
    return np.abs((points - origin) @ normal)


def test_anatomical_cuts_keep_the_asked_extent_about_the_ostia():
    """The same anatomy in every sample: cut 30 mm upstream of the first ostium and 120 mm
    beyond the last, the parent centerline runs 30 + (last - first) + 120 mm (1 mm: the cut
    planes are perpendicular to the centerline, so its arc length between them is the asked
    one up to the trim of its ends), the two new ends are planar loops in those planes
    (perpendicular to the centerline within 5 degrees: the cut takes the chord over a radius
    either side as the tangent, this test the first or last 2.5 mm), the ostium loops are the uncut parent's
    (within 0.01 mm: the branches are clipped by the same rule, against the parent's tube
    resampled from its new end), and the landmarks say where
    the cuts were. Asking for more than the sample has keeps that end whole, with a note."""
    truth = S.make_aorta(S.AortaParams(), "cut")
    aorta = ingest_surface(truth.mesh, "cut").aorta
    whole = extract_parent(aorta, "cut")
    par = extract_parent(aorta, "cut", proximal_mm=30.0, distal_mm=120.0)
    lo, first, last, hi = par.landmarks.abscissa
    assert (first, last) == pytest.approx(tuple(whole.landmarks.abscissa[1:3]), abs=1e-9)
    assert np.isnan(whole.landmarks.abscissa[[0, 3]]).all()
    assert lo == pytest.approx(first - 30.0) and hi == pytest.approx(last + 120.0)
    assert par.landmarks.length_mm == pytest.approx(whole.centerline.abscissa[-1], abs=1e-6)
    assert par.centerline.abscissa[-1] == pytest.approx(hi - lo, abs=1.0)
    assert [lp.branch for lp in par.loops] == [lp.branch for lp in whole.loops]
    for a, b in zip(par.loops, whole.loops, strict=True):
        pa = np.asarray(par.with_holes.points)[a.vertices]
        pb = np.asarray(whole.with_holes.points)[b.vertices]
        assert cKDTree(pb).query(pa)[0].max() < 0.01
    cl = par.centerline
    pts = np.asarray(par.with_holes.points)
    ends = [lp for lp in boundary_loops(par.filled)]
    assert len(ends) == 2
    for end, k in ((cl.points[0], 0), (cl.points[-1], -1)):
        lp = min(ends, key=lambda lp: np.linalg.norm(lp.center - end))
        tangent = cl.points[5] - cl.points[0] if k == 0 else cl.points[-1] - cl.points[-6]
        tangent /= np.linalg.norm(tangent)
        loop_pts = np.asarray(par.filled.points)[lp.point_ids]
        assert np.linalg.norm(lp.center - end) < 1.0
        normal = np.linalg.svd(loop_pts - loop_pts.mean(axis=0))[2][2]
        assert _plane_distance(loop_pts, loop_pts.mean(axis=0), normal).max() < 1e-6
        assert abs(normal @ tangent) > np.cos(np.radians(5.0))
    assert len(pts) < len(np.asarray(whole.with_holes.points))
    far = extract_parent(aorta, "cut", proximal_mm=first + 5.0, distal_mm=1000.0)
    assert np.isnan(far.landmarks.abscissa[[0, 3]]).all()
    assert far.centerline.abscissa[-1] == pytest.approx(whole.centerline.abscissa[-1], abs=1e-6)
    assert sum("kept whole" in n for n in far.notes) == 2
