"""Whole-aorta surfaces (ssm_lib.geometry.whole): a cylinder parent on the common grid with
straight tubes, where every answer is known: one manifold surface, open at its flat ends, the
walls where they should be, labelled per part, no triangle through another."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.geometry.mesh import boundary_loops, edge_face_counts
from ssm_lib.geometry.remesh import grid
from ssm_lib.geometry.whole import Tube, tube_surface, whole_surface
from ssm_lib.shape.generate import self_intersections

R, L = 12.0, 200.0  # the parent: a cylinder of radius 12 along z, 200 mm long
N_XI, N_ETA = 100, 100


def parent():
    g = grid(N_XI, N_ETA)
    return np.c_[R * np.cos(g.xi), R * np.sin(g.xi), L * g.eta], g.faces


def straight(start, direction, length, radius, k=24):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    s = np.linspace(0, length, k)
    return np.asarray(start, float) + s[:, None] * d, np.full(k, float(radius))


@pytest.fixture(scope="module")
def surface():
    pts, faces = parent()
    lsa = Tube("LSA", *straight([R - 0.8, 0, 100], [1, 0, 0], 30.0, 4.0))
    lcca = Tube("LCCA", *straight([0, R - 0.8, 130], [0, 1, 1], 30.0, 3.0))
    return whole_surface(pts, faces, N_XI, [lsa, lcca]), (lsa, lcca)


def test_one_manifold_surface_open_at_its_four_ends(surface):
    """Every edge has one or two triangles (manifold), the boundary is four loops: the parent's
    two ends (radius 12) and the tubes' (radii 3 and 4), each flat on its plane (1e-6 mm) and
    perpendicular to its axis; one connected piece; no two triangles cross."""
    m, (lsa, lcca) = surface
    f = m.regular_faces
    _, counts = edge_face_counts(f)
    assert counts.max() == 2
    loops = boundary_loops(m)
    assert sorted(round(float(lp.radius), 6) for lp in loops) == [3.0, 4.0, R, R]
    pts = np.asarray(m.points)
    for lp in loops:
        ring = pts[lp.point_ids]
        c = ring.mean(axis=0)
        _, _, vt = np.linalg.svd(ring - c)
        assert np.abs((ring - c) @ vt[-1]).max() < 1e-6  # flat
    tube_end = [lp for lp in loops if abs(lp.radius - 3.0) < 1e-6][0]
    axis = lcca.points[-1] - lcca.points[-2]
    assert np.abs((pts[tube_end.point_ids] - lcca.points[-1]) @ axis).max() < 1e-6
    assert m.connectivity().cell_data["RegionId"].max() == 0
    assert len(self_intersections(pts, f)) == 0


def test_the_walls_lie_where_they_should(surface):
    """Away from the junctions (more than 6 mm from a tube's ostium) the parent wall lies on the
    cylinder and each tube's wall at its radius from its axis, to 1e-6 mm; near a junction the
    fillet lies outside both (it fills the crease) and within 3 mm of them."""
    m, tubes = surface
    pts = np.asarray(m.points)
    cells = m.cell_data["label"]
    f = m.regular_faces
    near = np.zeros(len(pts), bool)
    for t in tubes:
        near |= np.linalg.norm(pts - t.points[0], axis=1) < 6.0 + t.radius[0]
    wall = np.unique(f[cells == 0].ravel())
    far = wall[~near[wall]]
    assert np.abs(np.hypot(pts[far, 0], pts[far, 1]) - R).max() < 1e-6
    for j, t in enumerate(tubes, start=1):
        mine = np.unique(f[cells == j].ravel())
        mine = mine[~near[mine]]
        d = t.points[-1] - t.points[0]
        d /= np.linalg.norm(d)
        off = pts[mine] - t.points[0]
        radial = np.linalg.norm(off - (off @ d)[:, None] * d, axis=1)
        assert np.abs(radial - t.radius[0]).max() < 1e-6, t.name
    # the fillet: it fills the crease (outside the cylinder; the smoothing pulls the convex
    # walls in by at most 0.05 mm) and stays within the 3 mm blend of the two walls
    fil = np.flatnonzero(near)
    to_parent = np.hypot(pts[fil, 0], pts[fil, 1]) - R
    assert to_parent.min() > -0.05
    to_tube = np.full(len(fil), np.inf)
    for t in tubes:
        d = (t.points[-1] - t.points[0]) / np.linalg.norm(t.points[-1] - t.points[0])
        off = pts[fil] - t.points[0]
        to_tube = np.minimum(
            to_tube, np.abs(np.linalg.norm(off - (off @ d)[:, None] * d, axis=1) - t.radius[0])
        )
    assert np.minimum(np.abs(to_parent), to_tube).max() < 3.0


def test_labels_name_the_parts(surface):
    """label 0 is the parent wall, 1 and 2 the tubes in the order given, with their names."""
    m, _ = surface
    assert m.field_data["labels"].tolist() == ["parent", "LSA", "LCCA"]
    assert set(np.unique(m.cell_data["label"])) == {0, 1, 2}


def test_a_tube_is_a_closed_outward_surface():
    """tube_surface: closed (every edge twice), positive volume close to pi r^2 length."""
    p, r = straight([0, 0, 0], [0, 0, 1], 50.0, 5.0, k=30)
    v, f = tube_surface(p, r, sides=64)
    _, counts = edge_face_counts(f)
    assert (counts == 2).all()
    t = v[f]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6
    assert vol == pytest.approx(
        np.pi * 25 * 50 * (64 / (2 * np.pi)) * np.sin(2 * np.pi / 64), rel=1e-9
    )


def test_a_lofted_vessel_meets_the_parent_at_its_ostium():
    """With the parent's GSDF (a disc of radius 6 on the wall round where a tube of radius 4
    leaves it), the vessel is lofted onto the disc's edge: one manifold surface with four flat
    open ends, the vessel's label meeting the parent's exactly along the GSDF zero contour
    (1e-6 mm), the parent wall untouched outside it, the tube's wall at its radius beyond the
    fillet, and no triangles crossing."""
    from ssm_lib.shape.generate import seam_points

    pts, faces = parent()
    gsdf = np.hypot(R * np.arctan2(pts[:, 1], pts[:, 0]), pts[:, 2] - 100.0) - 6.0
    lsa = Tube("LSA", *straight([R, 0, 100], [1, 0, 0], 30.0, 4.0))
    m = whole_surface(pts, faces, N_XI, [lsa], gsdf=gsdf)
    assert m.field_data["route"].tolist() == ["loft"]
    _, counts = edge_face_counts(m.regular_faces)
    assert counts.max() == 2
    # the parent's ends are cut across its 100-gon: points on the chords, R (1 - cos(pi/100))
    # = 0.006 mm inside the circle at most
    radii = sorted(float(lp.radius) for lp in boundary_loops(m))
    np.testing.assert_allclose(radii, [4.0, R, R], atol=0.006)
    assert len(self_intersections(np.asarray(m.points), m.regular_faces)) == 0
    seam = seam_points(m, 1)
    # on the cylinder, 6 mm (along the surface) from (R, 0, 100): the contour of this GSDF
    along = np.hypot(R * np.arctan2(seam[:, 1], seam[:, 0]), seam[:, 2] - 100.0)
    assert np.abs(np.hypot(seam[:, 0], seam[:, 1]) - R).max() < 0.006  # on the 100-gon wall
    # the model's contour is the GSDF interpolated linearly on the grid's edges (2 mm rings):
    # within 0.15 mm of the true circle; the seam is that contour itself
    assert np.abs(along - 6.0).max() < 0.15
    from ssm_lib.shape.generate import densify, line_segments, shape_mesh, zero_level_set

    contour = densify(line_segments(zero_level_set(shape_mesh(np.c_[pts, gsdf], faces))), 0.1)
    d = np.linalg.norm(seam[:, None] - contour[None], axis=-1)
    assert max(d.min(axis=1).max(), d.min(axis=0).max()) < 0.06  # the 0.1 mm sampling
    v = np.asarray(m.points)
    tube = np.unique(m.regular_faces[m.cell_data["label"] == 1].ravel())
    far = tube[v[tube, 0] > R + 4.0 + 1.0]  # beyond the fillet (it ends 4 mm up the vessel)
    assert np.abs(np.hypot(v[far, 1], v[far, 2] - 100.0) - 4.0).max() < 1e-6


@pytest.mark.parametrize("route", ["loft", "boolean"])
@pytest.mark.parametrize("flip", [False, True])
def test_the_whole_surface_faces_outward_whatever_the_grids_winding(route, flip):
    """On a cylinder parent with one vessel, both routes give triangles facing outward (the
    surface closed by a fan at each open end has a positive volume, and every triangle's
    normal points away from the axis of the part it belongs to) with the grid's faces wound
    either way."""
    from ssm_lib.geometry.whole import close_loops

    pts, faces = parent()
    if flip:
        faces = faces[:, ::-1].copy()
    gsdf = np.hypot(R * np.arctan2(pts[:, 1], pts[:, 0]), pts[:, 2] - 100.0) - 6.0
    lsa = Tube("LSA", *straight([R, 0, 100], [1, 0, 0], 30.0, 4.0))
    m = whole_surface(pts, faces, N_XI, [lsa], gsdf=gsdf, route=route)
    assert m.field_data["route"].tolist() == [route]
    f = m.regular_faces
    v, closed = close_loops(np.asarray(m.points), f)
    np.testing.assert_array_equal(closed[: len(f)], f)  # closing it kept the winding
    t = v[closed]
    assert np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() > 0
    n = np.cross(t[: len(f), 1] - t[: len(f), 0], t[: len(f), 2] - t[: len(f), 0])
    c = t[: len(f)].mean(axis=1)
    lab = m.cell_data["label"]
    radial_parent = c.copy()
    radial_parent[:, 2] = 0.0  # away from the z axis
    radial_tube = c - np.array([0.0, 0.0, 100.0])
    radial_tube[:, 0] = 0.0  # away from the vessel's axis (x, at z = 100)
    ok_parent = (n * radial_parent).sum(1)[lab == 0] > 0
    far = (lab == 1) & (c[:, 0] > R + 5.0)  # the tube beyond its fillet
    ok_tube = (n * radial_tube).sum(1)[far] > 0
    assert ok_parent.all() and ok_tube.all()


def test_cut_beyond_takes_all_of_a_vessel_that_curves_on_past_its_end():
    """An L-shaped tube (radius 2: 20 mm along x, then 30 mm along y) cut at x = 10 by a plane
    across it: the local cut (a cylinder of 5 mm beyond the plane) leaves the part after the bend
    behind as a loose piece; ``pieces=True`` takes all that runs on past the plane (nothing of
    the mesh beyond x = 10 is left) and keeps a second tube that lies beyond the plane elsewhere
    (20 mm to the side)."""
    import pyvista as pv

    from ssm_lib.geometry.whole import EndPlane, cut_beyond

    s = np.linspace(0, 1, 40)[:, None]
    bend = np.vstack([s * [20.0, 0, 0], [20.0, 0, 0] + s[1:] * [0, 30.0, 0]])
    v, f = tube_surface(bend, np.full(len(bend), 2.0), sides=24)
    side_v, side_f = tube_surface(*straight([12, -20, 0], [1, 0, 0], 10.0, 2.0), sides=24)
    mesh = pv.PolyData.from_regular_faces(np.vstack([v, side_v]), np.vstack([f, side_f + len(v)]))
    plane = EndPlane(np.array([10.0, 0, 0]), np.array([1.0, 0, 0]), 1)
    local = cut_beyond(mesh, [plane], [5.0])
    assert (
        local.connectivity().cell_data["RegionId"].max() == 2
    )  # the stub, the loose piece, the side tube
    cut = cut_beyond(mesh, [plane], [5.0], pieces=True)
    pts = np.asarray(cut.points)
    main = pts[pts[:, 1] > -10]
    assert main[:, 0].max() == pytest.approx(10.0, abs=1e-6)  # the vessel: to its plane
    side = pts[pts[:, 1] < -10]
    assert side[:, 0].max() > 20.0  # the tube to the side is kept whole
    assert cut.connectivity().cell_data["RegionId"].max() == 1


def test_two_vessels_in_one_ostium_take_the_hybrid_route():
    """One GSDF disc (radius 8) that two vessels leave through (a shared ostium, as in a bovine
    arch): the first is lofted onto the disc's contour, the second, which cannot be (the contour
    is taken), is united with the rest by manifold3d; the result is one manifold surface with
    no crossing triangles, open at its 4 flat ends, labelled parent and both vessels, facing
    outward; the second vessel's end is on its end plane (no cutter: 1e-6 mm)."""
    from ssm_lib.geometry.whole import close_loops
    from ssm_lib.shape.generate import whole_problems

    pts, faces = parent()
    gsdf = np.hypot(R * np.arctan2(pts[:, 1], pts[:, 0]), pts[:, 2] - 100.0) - 8.0
    bca = Tube("BCA", *straight([R, 0, 98], [1, 0, 0], 30.0, 4.0))
    lcca = Tube("LCCA", *straight([R - 1.0, 0, 104], [1, 0, 1], 30.0, 2.5))
    m = whole_surface(pts, faces, N_XI, [bca, lcca], gsdf=gsdf)
    assert m.field_data["route"].tolist() == ["loft+boolean"]
    assert whole_problems(m, 4) == []
    assert set(np.unique(m.cell_data["label"])) == {0, 1, 2}
    f = m.regular_faces
    v, closed = close_loops(np.asarray(m.points), f)
    np.testing.assert_array_equal(closed[: len(f)], f)  # already outward
    end = [lp for lp in boundary_loops(m) if abs(lp.radius - 2.5) < 0.1][0]
    axis = (lcca.points[-1] - lcca.points[-2]) / np.linalg.norm(lcca.points[-1] - lcca.points[-2])
    assert np.abs((np.asarray(m.points)[end.point_ids] - lcca.points[-1]) @ axis).max() < 1e-6


def test_a_shared_ostium_vessel_that_starts_off_the_wall_still_joins_it():
    """The second vessel of a shared ostium whose first point lies 6 mm outside the parent (the
    model's vessel block moved it off the trunk, as random draws do): it is made to start one
    radius inside the nearest wall, so the whole surface is still one manifold piece with 4 ends
    and no crossing triangles (before: the tube 1.7 mm off the wall, "2 pieces")."""
    from ssm_lib.shape.generate import whole_problems

    pts, faces = parent()
    gsdf = np.hypot(R * np.arctan2(pts[:, 1], pts[:, 0]), pts[:, 2] - 100.0) - 8.0
    bca = Tube("BCA", *straight([R, 0, 98], [1, 0, 0], 30.0, 4.0))
    lcca = Tube("LCCA", *straight([R + 6.0, 0, 110], [1, 0, 1], 30.0, 2.5))
    m = whole_surface(pts, faces, N_XI, [bca, lcca], gsdf=gsdf)
    assert m.field_data["route"].tolist() == ["loft+boolean"]
    assert whole_problems(m, 4) == []


def test_a_fillet_that_folds_is_made_longer():
    """A vessel of radius 4.5 leaving the cylinder at 30 degrees to its wall from an ostium
    disc of radius 8 (the contour reaches far up its side): with the fillet arriving one first
    radius up the vessel the blend folds through the tube (crossing triangles); whole_mesh tries
    the longer fillets of FILLET_LENGTHS and keeps one whose triangles do not cross (here the
    third, 3 radii)."""
    from ssm_lib.shape.generate import FILLET_LENGTHS, self_intersections, whole_mesh

    pts, faces = parent()
    gsdf = np.hypot(R * np.arctan2(pts[:, 1], pts[:, 0]), pts[:, 2] - 100.0) - 8.0
    p, r = straight([R - 1.0, 0, 100], [1, 0, 1.7], 40.0, 4.5, k=24)
    values = np.vstack([np.c_[pts, gsdf], np.c_[p, r]])
    args = (values, faces, N_XI, len(pts), ["LSA"], 24)
    short = whole_mesh(*args, fillet=FILLET_LENGTHS[0])
    assert len(self_intersections(np.asarray(short.points), short.regular_faces)) > 0
    m = whole_mesh(*args)
    assert m.field_data["route"].tolist() == ["loft"]
    assert len(self_intersections(np.asarray(m.points), m.regular_faces)) == 0
