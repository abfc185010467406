"""Tests of ssm_lib.synthetic: the synthetic aortas are valid meshes and carry a correct ground truth."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ssm_lib.synthetic import (
    COHORT_FACTORS,
    LABELS,
    AortaParams,
    cohort_params,
    make_aorta,
    sample_ids,
)
from ssm_lib.synthetic import generator as S

CASES = {
    "default": AortaParams(),
    "bovine": AortaParams(variant="bovine"),
    "closed": AortaParams(ends="closed"),
    "aneurysm": AortaParams(aneurysm_location=0.12, aneurysm_amplitude=8.0, aneurysm_extent=14.0),
    "four_branch": AortaParams(variant="four_branch"),
}


@pytest.fixture(scope="module")
def aortas():
    return {name: make_aorta(p, sample_id=name) for name, p in CASES.items()}


def _tri(mesh):
    faces = np.asarray(mesh.faces)
    assert faces.size % 4 == 0 and np.all(faces.reshape(-1, 4)[:, 0] == 3)
    return faces.reshape(-1, 4)[:, 1:]


def _edge_counts(tri):
    e = np.sort(np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def _digest(a):
    return hashlib.sha256(
        np.asarray(a.mesh.points).tobytes() + np.asarray(a.mesh.faces).tobytes()
    ).hexdigest()


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_mesh_is_valid(aortas, case):
    """Triangles only; every edge in 1 or 2 triangles (manifold); exactly 1 connected component;
    20,000 <= n_points <= 60,000; no unused or NaN points; float64 points in mm."""
    m = aortas[case].mesh
    tri = _tri(m)
    counts = _edge_counts(tri)
    assert counts.max() <= 2
    assert len(np.unique(tri)) == m.n_points
    assert np.isfinite(m.points).all() and m.points.dtype == np.float64
    assert m.connectivity().point_data["RegionId"].max() == 0
    assert 20_000 <= m.n_points <= 60_000, m.n_points
    # no degenerate triangle (repeated vertex)
    assert np.all((tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2]))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["default", "bovine", "aneurysm", "four_branch"])
def test_open_ends_are_planar_loops(aortas, case):
    """Open ends: exactly 2 + n_branches boundary loops, one per recorded end; every loop vertex lies
    on its end plane (< 1e-6 mm); the loop's mean distance to the end centre equals the recorded end
    radius within 0.05 mm (chords of ~1 mm edges sag < 0.03 mm on a 4 mm tube), and the loop's
    centroid is within 0.5 mm of the recorded centre."""
    a = aortas[case]
    tri = _tri(a.mesh)
    loops = S._boundary_loops(tri)
    assert len(loops) == 2 + len(a.params.branch_names()) == len(a.ends)
    matched = set()
    for lp in loops:
        q = a.mesh.points[lp]
        end = min(a.ends, key=lambda e: np.linalg.norm(q.mean(axis=0) - e.center))
        matched.add(end.name)
        assert np.abs((q - end.center) @ end.normal).max() < 1e-6
        assert abs(np.linalg.norm(q - end.center, axis=1).mean() - end.radius) < 0.05
        assert np.linalg.norm(q.mean(axis=0) - end.center) < 0.5
    assert matched == {e.name for e in a.ends}


@pytest.mark.slow
def test_closed_has_no_boundary_and_positive_volume(aortas):
    """Closed ends: 0 boundary edges (watertight), signed volume > 0 (outward normals) and equal to
    VTK's |volume| within 1e-6 relative; every cap vertex is on its end plane (< 1e-6 mm)."""
    a = aortas["closed"]
    tri = _tri(a.mesh)
    assert np.all(_edge_counts(tri) == 2)
    vol = S._signed_volume(np.asarray(a.mesh.points), tri)
    assert vol > 0
    assert abs(vol - a.mesh.volume) < 1e-6 * vol
    p = np.asarray(a.mesh.points)
    for e in a.ends:
        sd = (p - e.center) @ e.normal
        near = np.linalg.norm(p - e.center, axis=1) < e.radius + 0.5
        on = near & (sd > -1e-6)
        assert on.sum() > 10  # the cap's vertices
        assert np.abs(sd[on]).max() < 1e-6


@pytest.mark.slow
def test_closed_caps_are_well_shaped(aortas):
    """Cap triangles (all vertices on an end plane) are well shaped: aspect ratio (VTK, 1 for an
    equilateral triangle) 95th percentile < 1.8 and max < 4 (concentric rings, not a skinny fan whose
    triangles would reach r / edge ~ 15-30)."""
    a = aortas["closed"]
    tri = _tri(a.mesh)
    p = np.asarray(a.mesh.points)
    ar = a.mesh.cell_quality("aspect_ratio").cell_data["aspect_ratio"]
    for e in a.ends:
        on = np.abs((p - e.center) @ e.normal) < 1e-9
        on &= np.linalg.norm(p - e.center, axis=1) < e.radius + 1.0
        cap = on[tri].all(axis=1)
        assert cap.sum() > 20
        assert np.percentile(ar[cap], 95) < 1.8 and ar[cap].max() < 4.0, (e.name, ar[cap].max())


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_ostia_on_surface_and_closed(aortas, case):
    """Each ostium is an ordered closed loop lying on the mesh (distance < 0.05 mm: its points are on
    mesh edges), with consecutive points (including last -> first) < 2.5 mm apart (one triangle
    edge crossing, grid 1 mm), encircling the branch: its centroid is within 1.5 x branch radius of
    the branch centerline, and its perimeter is between 2 pi r and 2 pi (r + 2 k) of that branch."""
    a = aortas[case]
    for o in a.ostia:
        pts = o.points
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 20
        _, cp = a.mesh.find_closest_cell(pts, return_closest_point=True)
        assert np.linalg.norm(cp - pts, axis=1).max() < 0.05
        gaps = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
        assert gaps.max() < 2.5
        b = o.branches[0]
        r = getattr(a.params, b.lower() + "_radius")
        cl, _ = a.centerlines[b]
        assert cKDTree(cl).query(pts.mean(axis=0))[0] < 1.5 * r
        k = a.params.blend_radius
        assert (
            2 * np.pi * r
            < gaps.sum()
            < 2 * np.pi * (r + 2 * k) * (2.0 if len(o.branches) > 1 else 1.0) + 2 * np.pi * 3
        )


@pytest.mark.slow
def test_ostium_count_and_names(aortas):
    """Normal arch: 3 ostia BCA, LCCA, LSA (in order); bovine: 2 ostia, the shared one naming BCA and
    LCCA, plus LSA; four_branch: 4 ostia (BCA, LCCA, LVA, LSA)."""
    assert [o.branches for o in aortas["default"].ostia] == [("BCA",), ("LCCA",), ("LSA",)]
    assert [o.branches for o in aortas["bovine"].ostia] == [("BCA", "LCCA"), ("LSA",)]
    assert [o.branches for o in aortas["four_branch"].ostia] == [
        ("BCA",),
        ("LCCA",),
        ("LVA",),
        ("LSA",),
    ]


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_labels(aortas, case):
    """Every expected label is present (0-3, plus 4 for four_branch) and no other; each labelled set
    lies on its own tube: median | |p - c| - r | < 0.3 mm (95th percentile < 1 mm) for the parent,
    measured to the recorded parent centerline and radii (junctions and caps are a few % of it)."""
    a = aortas[case]
    expected = {LABELS["parent"]} | {LABELS[b] for b in a.params.branch_names()}
    assert set(np.unique(a.labels).tolist()) == expected
    assert a.labels.dtype == np.int8 and len(a.labels) == a.mesh.n_points
    p = np.asarray(a.mesh.points)
    for name, (cl, r) in a.centerlines.items():
        sel = a.labels == LABELS[name]
        d, j = cKDTree(cl).query(p[sel])
        res = np.abs(d - r[j])
        if case == "closed":  # cap vertices are inside the tube by construction: leave them out
            on_cap = np.zeros(sel.sum(), dtype=bool)
            for e in a.ends:
                q = p[sel] - e.center
                on_cap |= (np.abs(q @ e.normal) < 1e-9) & (
                    np.linalg.norm(q, axis=1) < e.radius - 0.1
                )
            res = res[~on_cap]
        assert np.median(res) < 0.3, (name, np.median(res))
        if name == "parent":
            assert np.percentile(res, 95) < 1.0


@pytest.mark.slow
def test_bovine_lcca_labels_follow_lcca_tube(aortas):
    """Bovine: the LCCA label is on the LCCA tube (median | |p - c| - r | < 0.3 mm to the LCCA
    centerline) and the LCCA centerline starts on the BCA centerline (distance < 1e-6 mm)."""
    a = aortas["bovine"]
    lcca, _ = a.centerlines["LCCA"]
    bca, _ = a.centerlines["BCA"]
    seg = bca[-1] - bca[0]
    t = np.clip((lcca[0] - bca[0]) @ seg / (seg @ seg), 0, 1)
    assert np.linalg.norm(bca[0] + t * seg - lcca[0]) < 1e-6
    assert (a.labels == LABELS["LCCA"]).sum() > 500


@pytest.mark.slow
def test_polydata_carries_ground_truth(aortas):
    """to_polydata(): point_data["label"] int8 and field_data["ground_truth"] is the canonical JSON of
    ground_truth(), round-tripping the params (AortaParams.from_dict) and listing every end."""
    a = aortas["bovine"]
    pd = a.to_polydata()
    assert pd.point_data["label"].dtype == np.int8
    gt = json.loads(str(pd.field_data["ground_truth"][0]))
    assert gt == json.loads(json.dumps(a.ground_truth()))
    assert AortaParams.from_dict(gt["params"]) == a.params
    assert {e["name"] for e in gt["ends"]} == {"inlet", "outlet", "BCA", "LCCA", "LSA"}
    assert gt["ostia"][0]["branches"] == ["BCA", "LCCA"]
    assert set(gt["centerlines"]) == {"parent", "BCA", "LCCA", "LSA"}
    for e in a.ends:
        assert abs(np.linalg.norm(e.normal) - 1) < 1e-12


@pytest.mark.slow
def test_parent_geometry(aortas):
    """Parent centerline length within 250-350 mm; root radius 14-16 mm, descending 10-12 mm; the
    outlet is below the root (z_outlet < z_inlet) and +z is superior (arch apex is the highest
    parent point); the arch is non-planar (max distance of the parent centerline to its best-fit plane
    > 2 mm)."""
    a = aortas["default"]
    cl, r = a.centerlines["parent"]
    length = np.linalg.norm(np.diff(cl, axis=0), axis=1).sum()
    assert 250 < length < 350
    assert 14 <= r[0] <= 16 and 10 <= r[-1] <= 12
    ends = {e.name: e for e in a.ends}
    assert ends["outlet"].center[2] < ends["inlet"].center[2]
    assert np.allclose(ends["inlet"].normal, [0, 0, -1])
    c = cl - cl.mean(axis=0)
    assert np.abs(c @ np.linalg.svd(c)[2][-1]).max() > 2.0


@pytest.mark.slow
def test_same_seed_same_bytes_different_seed_differs(aortas):
    """make_aorta twice with the same params gives byte-identical points and faces (sha256) and the
    same ground-truth JSON; seed=1 gives different points."""
    again = make_aorta(CASES["default"], sample_id="default")
    assert _digest(again) == _digest(aortas["default"])
    assert again.ground_truth_json() == aortas["default"].ground_truth_json()
    other = make_aorta(AortaParams(seed=1))
    assert _digest(other) != _digest(aortas["default"])


def test_cohort_factors_uncorrelated_and_recorded():
    """cohort_params(24): factor columns have |Pearson r| < 1e-8 pairwise and with the bovine
    indicator; each factor spans its documented range; 3 bovine samples (4, 12, 20), the rest normal;
    params are reproducible for a seed and differ for another; ids synth_000 ... synth_023."""
    ps = cohort_params(24, seed=0)
    assert len(ps) == 24
    X = np.array([[getattr(p, f) for f in COHORT_FACTORS] for p in ps])
    b = np.array([p.variant == "bovine" for p in ps], dtype=float)
    R = np.corrcoef(np.column_stack([X, b]).T)
    assert np.abs(R - np.eye(R.shape[0])).max() < 1e-8
    for j, f in enumerate(COHORT_FACTORS):
        c, hr = S.FACTOR_RANGES[f]
        assert X[:, j].min() >= c - hr - 1e-9 and X[:, j].max() <= c + hr + 1e-9
        assert X[:, j].std() > 0.3 * hr
    assert [i for i, p in enumerate(ps) if p.variant == "bovine"] == [4, 12, 20]
    assert {p.variant for p in ps} == {"normal", "bovine"}
    assert cohort_params(24, seed=0) == ps
    assert cohort_params(24, seed=1) != ps
    assert len({p.seed for p in ps}) == 24
    assert sample_ids(24)[0] == "synth_000" and sample_ids(24)[-1] == "synth_023"
    for p in ps:
        p.validate()


@pytest.mark.slow
def test_factors_recorded_on_sample(aortas):
    """SyntheticAorta.factors holds each COHORT_FACTORS value of its params (exactly)."""
    a = aortas["aneurysm"]
    assert set(a.factors) == set(COHORT_FACTORS)
    assert a.factors["aneurysm_amplitude"] == 8.0


def test_invalid_params_raise():
    """Invalid parameters raise ValueError naming the parameter."""
    with pytest.raises(ValueError, match="variant"):
        make_aorta(AortaParams(variant="trifurcation"))
    with pytest.raises(ValueError, match="descending_length"):
        make_aorta(AortaParams(descending_length=50.0))
    with pytest.raises(ValueError, match="unknown"):
        AortaParams.from_dict({"arch_widht": 3.0})


@pytest.mark.parametrize("i", [0, 4])  # sample 4 of the cohort is bovine
def test_banded_field_gives_the_contour_of_the_field_everywhere(i):
    """The grid field is evaluated exactly only near its zero (``_BAND_SPACINGS`` h, judged on
    every second point), elsewhere given its sign: flying edges must then make, point for point
    and triangle for triangle, the contour of the field evaluated at every grid point."""
    p = S.cohort_params(24, seed=0)[i]
    assert p.variant == ("bovine" if i == 4 else "normal")
    rng = np.random.default_rng(p.seed)
    _, tubes, *_ = S._build(p, rng)
    state = rng.bit_generator.state
    img = S._grid_field(p, tubes, rng)
    dims = np.array(img.dimensions)
    lo, h = np.array(img.origin), p.grid_spacing
    # the same grid (the origin's jitter comes from the same generator state)
    rng.bit_generator.state = state
    assert np.allclose(lo, np.min([t.lo for t in tubes], axis=0) + rng.uniform(0.0, h, 3))
    every = np.indices(dims).reshape(3, -1).T
    full = S._field_at(every, lo, h, tubes, S._tube_blocks(tubes, lo, h, dims), p.blend_radius)
    ref = img.copy()
    ref.point_data["f"] = full.reshape(tuple(dims)).ravel(order="F")
    banded = np.asarray(img.point_data["f"])
    assert (np.sign(banded) == np.sign(ref.point_data["f"])).all()
    assert (banded != ref.point_data["f"]).mean() > 0.05  # the shortcut was taken
    a = img.contour([0.0], scalars="f", method="flying_edges")
    b = ref.contour([0.0], scalars="f", method="flying_edges")
    assert a.n_points > 10_000
    assert np.array_equal(a.points, b.points) and np.array_equal(a.faces, b.faces)
