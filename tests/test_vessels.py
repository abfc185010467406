"""The head vessels as geometry (ssm_lib.geometry.vessels): analytic branches on a straight
parent first (closed-form start, length, points, radii and takeoff angle), then the rules
(division, a short vessel, a shared ostium, slots)."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.errors import SampleError
from ssm_lib.geometry.centerline import Centerline, arc_length
from ssm_lib.geometry.vessels import (
    extract_vessel,
    extract_vessels,
    ostium_plane,
    parting,
    slot_order,
)

R_PARENT = 10.0  # mm, the parent: a cylinder along z, its axis x = y = 0


def parent_centerline() -> Centerline:
    z = np.linspace(-100, 100, 401)
    pts = np.c_[np.zeros_like(z), np.zeros_like(z), z]
    return Centerline(pts, np.full(len(z), R_PARENT), arc_length(pts))


def stage01(points: np.ndarray, radius: float) -> Centerline:
    """A branch centerline as stage 01 stores it: from the vessel's end inward."""
    pts = np.asarray(points, float)[::-1]
    return Centerline(pts, np.full(len(pts), radius), arc_length(pts))


def line(start, direction, length, step=0.5):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    s = np.append(np.arange(0.0, length, step), length)
    return np.asarray(start, float) + s[:, None] * d


def ostium_loop(direction, r, z0=0.0, n=64):
    """Where a straight tube of radius ``r`` from the parent's axis at z0 along ``direction``
    (in the x-z plane) meets the parent's wall x^2 + y^2 = R^2: the intersection curve."""
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    e1 = np.array([0.0, 1.0, 0.0])
    e2 = np.cross(d, e1)
    out = []
    for t in np.linspace(0, 2 * np.pi, n, endpoint=False):
        off = r * (np.cos(t) * e1 + np.sin(t) * e2)  # a point of the tube's section
        # along the tube axis from the parent axis: solve |(off + s d)_xy| = R for s > 0
        a = d[0] ** 2 + d[1] ** 2
        b = 2 * (off[0] * d[0] + off[1] * d[1])
        c = off[0] ** 2 + off[1] ** 2 - R_PARENT**2
        s = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
        out.append(np.array([0.0, 0.0, z0]) + off + s * d)
    return np.array(out)


def test_a_square_branch_on_a_cylinder():
    """A straight branch of radius 4 along +x from the parent's axis, 60 mm long: the vessel
    starts on the ostium's plane (x = the loop's mean x), runs 40 mm (the maximum) along x in 24
    even points of radius 4, and leaves at 90 degrees."""
    r = 4.0
    loop = ostium_loop([1, 0, 0], r)
    v = extract_vessel(
        "s", "LSA", [stage01(line([0, 0, 0], [1, 0, 0], 60.0), r)], loop, parent_centerline()
    )
    x0 = loop[:, 0].mean()
    assert 9.0 < x0 < R_PARENT  # the loop bends round the cylinder: its centroid is inside it
    assert v.length == pytest.approx(40.0) and v.stop == "max_length"
    assert v.points.shape == (24, 3) and v.radius.shape == (24,)
    np.testing.assert_allclose(v.points[:, 0], np.linspace(x0, x0 + 40.0, 24), atol=1e-9)
    np.testing.assert_allclose(v.points[:, 1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(v.radius, r)
    np.testing.assert_allclose(v.ostium_normal, [1, 0, 0], atol=1e-9)
    assert v.takeoff_angle == pytest.approx(90.0, abs=1e-6)
    steps = np.linalg.norm(np.diff(v.points, axis=0), axis=1)
    np.testing.assert_allclose(steps, 40.0 / 23)  # evenly spread


@pytest.mark.parametrize("tilt", [30.0, 60.0, 120.0])
def test_a_tilted_branch_takes_off_at_its_angle(tilt):
    """A branch in the x-z plane at ``tilt`` degrees from the parent's +z: the takeoff angle is
    the tilt (the vessel is straight, so its first 5 mm give its direction exactly), and the
    points stay on the branch's axis."""
    d = np.array([np.sin(np.radians(tilt)), 0.0, np.cos(np.radians(tilt))])
    loop = ostium_loop(d, 3.0)
    v = extract_vessel(
        "s", "LCCA", [stage01(line([0, 0, 0], d, 70.0), 3.0)], loop, parent_centerline()
    )
    assert v.takeoff_angle == pytest.approx(tilt, abs=1e-6)
    off_axis = np.linalg.norm(np.cross(v.points, d), axis=1)
    assert off_axis.max() < 1e-9
    assert v.length == pytest.approx(40.0)


def test_the_segmentation_end_and_the_minimum_length():
    """A branch whose segmentation holds 25 mm past the parent's axis runs to its end (15 mm
    beyond the wall, stop "segmentation_end"); one holding 13 mm (3 mm past the wall) fails its
    sample with the length and the minimum in the message."""
    loop = ostium_loop([1, 0, 0], 4.0)
    x0 = loop[:, 0].mean()
    v = extract_vessel(
        "s", "LSA", [stage01(line([0, 0, 0], [1, 0, 0], 25.0), 4.0)], loop, parent_centerline()
    )
    assert v.stop == "segmentation_end" and v.length == pytest.approx(25.0 - x0)
    with pytest.raises(
        SampleError, match=r"^s: the LSA runs 3\.\d mm from its ostium .*minimum is 5 mm"
    ):
        extract_vessel(
            "s", "LSA", [stage01(line([0, 0, 0], [1, 0, 0], 13.0), 4.0)], loop, parent_centerline()
        )


def test_a_division_ends_the_trunk():
    """The BCA with two ends (right subclavian, right carotid) sharing a straight trunk to x =
    30 mm, then bending apart: the vessel is the trunk, to where the two part (within a radius
    of the fork), stop "division"."""
    r = 4.0
    trunk = line([0, 0, 0], [1, 0, 0], 30.0)
    a = np.vstack([trunk, line(trunk[-1], [1, 0, 1], 30.0)[1:]])
    b = np.vstack([trunk, line(trunk[-1], [1, 0, -1], 30.0)[1:]])
    loop = ostium_loop([1, 0, 0], r)
    x0 = loop[:, 0].mean()
    v = extract_vessel("s", "BCA", [stage01(a, r), stage01(b, r)], loop, parent_centerline())
    assert v.stop == "division"
    assert 30.0 - x0 < v.length < 30.0 - x0 + r
    np.testing.assert_allclose(v.points[:, 2], 0.0, atol=0.5 * r)


def test_parting_of_two_centerlines():
    """Two lines together for 20 mm, then apart at 90 degrees: they part within one radius past
    the fork; a line parts from nothing of itself."""
    r = 2.0
    shared = line([0, 0, 0], [1, 0, 0], 20.0)
    a = np.vstack([shared, line(shared[-1], [0, 1, 0], 20.0)[1:]])
    cl_a = Centerline(a, np.full(len(a), r), arc_length(a))
    cl_s = Centerline(shared, np.full(len(shared), r), arc_length(shared))
    assert 20.0 < parting(cl_a, cl_s) <= 20.0 + r
    assert parting(cl_a, cl_a) == pytest.approx(cl_a.abscissa[-1])


def test_a_shared_ostium_the_second_branch_starts_at_its_own_takeoff():
    """A bovine arch: the BCA leaves along +x, the LCCA runs inside it for 15 mm and leaves
    along +z. Both have the shared loop's centroid and normal; the BCA starts on the plane, the
    LCCA where it parts from the BCA, its takeoff angle that of its own direction (0 degrees
    to the parent's +z)."""
    r = 4.0
    bca = line([0, 0, 0], [1, 0, 0], 60.0)
    lcca = np.vstack([bca[bca[:, 0] <= 15.0], line([15.0, 0, 0], [0, 0, 1], 50.0)[1:]])
    loop = ostium_loop([1, 0, 0], r)
    out = extract_vessels(
        "s",
        {
            "BCA": [stage01(bca, r)],
            "LCCA": [stage01(lcca, 3.0)],
            "LSA": [stage01(line([0, 0, 50], [1, 0, 0], 60), 3.0)],
        },
        [("BCA+LCCA", loop), ("LSA", ostium_loop([1, 0, 0], 3.0, z0=50.0))],
        parent_centerline(),
    )
    assert list(out) == ["BCA", "LCCA", "LSA"]
    assert out["BCA"].shared and out["LCCA"].shared and not out["LSA"].shared
    np.testing.assert_allclose(out["LCCA"].ostium_center, out["BCA"].ostium_center)
    start = out["LCCA"].points[0]
    assert 15.0 <= start[0] <= 15.0 + r and abs(start[2]) < r
    assert out["LCCA"].takeoff_angle < 30.0
    assert out["BCA"].takeoff_angle == pytest.approx(90.0, abs=1e-6)


def test_a_missing_slot_fails_the_sample():
    """Two arch branches (BCA, LSA): the sample fails, naming the missing LCCA and what it has."""
    with pytest.raises(SampleError, match=r"no LCCA among its arch branches \(has BCA, LSA\)"):
        extract_vessels(
            "s",
            {
                "BCA": [stage01(line([0, 0, 0], [1, 0, 0], 60), 4.0)],
                "LSA": [stage01(line([0, 0, 50], [1, 0, 0], 60), 3.0)],
            },
            [("BCA", ostium_loop([1, 0, 0], 4.0)), ("LSA", ostium_loop([1, 0, 0], 3.0, z0=50.0))],
            parent_centerline(),
        )


def test_slots_and_the_ostium_plane():
    """Slots go BCA, LCCA, further arch branches, LSA; the plane of a circle is its own, with
    the normal turned to the side asked for."""
    assert slot_order(["LSA", "ARCH4", "BCA", "LCCA"]) == ["BCA", "LCCA", "ARCH4", "LSA"]
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    circle = np.c_[np.cos(t), np.sin(t), np.full_like(t, 5.0)]
    c, n = ostium_plane(circle, [0, 0, -1])
    np.testing.assert_allclose(c, [0, 0, 5], atol=1e-12)
    np.testing.assert_allclose(n, [0, 0, -1], atol=1e-12)


def test_the_stage_datasets_round_trip():
    """Stage 01's branch centerlines and stage 05's vessels come back from their datasets as
    they went in (a sample without an LCCA: NaN and present=False in that slot)."""
    from ssm_lib.io.dataset import branch_centerlines_to_dataset, dataset_to_branch_centerlines
    from ssm_lib.pipeline.steps.vessels import dataset_to_vessels, vessels_datasets

    a = stage01(line([0, 0, 0], [1, 0, 0], 60.0), 4.0)
    b = stage01(line([0, 0, 50], [1, 0, 0], 50.0), 3.0)
    back = dataset_to_branch_centerlines(
        branch_centerlines_to_dataset([("s1", "BCA", a), ("s1", "BCA", b), ("s2", "LSA", b)])
    )
    assert {s: {k: len(v) for k, v in d.items()} for s, d in back.items()} == {
        "s1": {"BCA": 2},
        "s2": {"LSA": 1},
    }
    np.testing.assert_allclose(back["s1"]["BCA"][1].points, b.points)
    np.testing.assert_allclose(back["s1"]["BCA"][0].abscissa, a.abscissa)

    pc = parent_centerline()
    v1 = extract_vessels(
        "s1",
        {"BCA": [a], "LCCA": [b], "LSA": [b]},
        [
            ("BCA", ostium_loop([1, 0, 0], 4.0)),
            ("LCCA", ostium_loop([1, 0, 0], 3.0, 50.0)),
            ("LSA", ostium_loop([1, 0, 0], 3.0, 50.0)),
        ],
        pc,
    )
    v2 = {k: v for k, v in v1.items() if k != "LCCA"}
    ds = vessels_datasets({"s1": v1, "s2": v2}, 24, {"k": 24})["data"]
    assert ds["present"].values.tolist() == [[True, True, True], [True, False, True]]
    assert np.isnan(ds["points"].values[1, 1]).all()
    again = dataset_to_vessels(ds)
    assert list(again["s2"]) == ["BCA", "LSA"]
    np.testing.assert_allclose(again["s1"]["LCCA"].points, v1["LCCA"].points)
    assert (
        again["s1"]["BCA"].stop == v1["BCA"].stop and again["s1"]["BCA"].length == v1["BCA"].length
    )


def test_a_bovine_trunk_named_as_one_group_is_shared_out():
    """The cohort stage names a bovine trunk's ends "BCA+LCCA": the path ending farthest along
    the parent (toward the outlet, +z here) becomes the LCCA, which starts where it leaves the
    BCA; the BCA keeps the other path."""
    r = 4.0
    bca = line([0, 0, 0], [1, 0, 0], 60.0)
    lcca = np.vstack([bca[bca[:, 0] <= 15.0], line([15.0, 0, 0], [0, 0, 1], 50.0)[1:]])
    lsa = stage01(line([0, 0, 50], [1, 0, 0], 60), 3.0)
    out = extract_vessels(
        "s",
        {"BCA+LCCA": [stage01(lcca, 3.0), stage01(bca, r)], "LSA": [lsa]},
        [("BCA+LCCA", ostium_loop([1, 0, 0], r)), ("LSA", ostium_loop([1, 0, 0], 3.0, z0=50.0))],
        parent_centerline(),
    )
    assert list(out) == ["BCA", "LCCA", "LSA"]
    assert abs(out["BCA"].points[-1, 2]) < 1e-9  # the straight one along x
    assert out["LCCA"].points[-1, 2] > 20.0 and out["LCCA"].points[0, 0] >= 15.0
    with pytest.raises(SampleError, match="the branch group BCA\\+LCCA has 1 vessel ends for 2"):
        extract_vessels(
            "s",
            {"BCA+LCCA": [stage01(bca, r)], "LSA": [lsa]},
            [("BCA+LCCA", ostium_loop([1, 0, 0], r))],
            parent_centerline(),
        )


def test_an_ostium_without_a_vessel_end_fails_the_sample():
    """Three ostia but vessel ends for two (the cohort stage found no end for the LCCA): the
    sample fails, saying the LCCA's ostium has no vessel end, rather than lending it another
    branch's centerline."""
    with pytest.raises(
        SampleError,
        match=r"no vessel end comes through the LCCA ostium \(the vessel ends found reach the BCA, LSA ostia only\)",
    ):
        extract_vessels(
            "s",
            {
                "BCA": [stage01(line([0, 0, 0], [1, 0, 0], 60), 4.0)],
                "LSA": [stage01(line([0, 0, 50], [1, 0, 0], 60), 3.0)],
            },
            [
                ("BCA", ostium_loop([1, 0, 0], 4.0)),
                ("LCCA", ostium_loop([1, 0, 0], 3.0, z0=25.0)),
                ("LSA", ostium_loop([1, 0, 0], 3.0, z0=50.0)),
            ],
            parent_centerline(),
        )


def test_the_vessel_starts_where_its_path_crosses_its_own_ostium():
    """A path that first crosses the (infinite) ostium plane 30 mm from the ostium, elsewhere on
    the parent (as a path lent from another branch's ostium does), turns back into the parent and
    then leaves through its ostium at z = 30: the vessel starts at that second crossing, on
    the plane, within its radius of the ostium's centre."""
    r = 3.0
    loop = ostium_loop([1, 0, 0], r, z0=30.0)
    x0 = loop[:, 0].mean()
    path = np.vstack(
        [
            line([0, 0, 0], [1, 0, 0], x0 + 4.0),
            line([x0 + 4.0, 0, 0], [-1, 0, 0], 8.0)[1:],
            line([x0 - 4.0, 0, 0], [0, 0, 1], 30.0)[1:],
            line([x0 - 4.0, 0, 30.0], [1, 0, 0], 50.0)[1:],
        ]
    )
    v = extract_vessel("s", "LCCA", [stage01(path, r)], loop, parent_centerline())
    assert v.points[0][0] == pytest.approx(x0, abs=1e-6)
    assert np.linalg.norm(v.points[0] - [x0, 0, 30.0]) < r
    assert np.all(v.points[:, 2] == pytest.approx(30.0))
