"""CFD cases (ssm_lib.cfd, ssm sample, the cases stage): analytic cases first (the boundary
conditions' closed forms, a capped cylinder whose volume is known), then checks that must fail on
broken cases, then cases drawn from a whole-aorta model, re-checked from their files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ssm_lib.cfd.boundary import MMHG, boundary_conditions, murray_split, windkessel
from ssm_lib.cfd.caps import cap_whole_surface
from ssm_lib.cfd.checks import flow_problems, surface_problems, volume_problems, volume_tolerance
from ssm_lib.cfd.volume import VolumeMesh, signed_volumes, tetrahedralize


def _tube(radius=5.0, length=40.0, n=64, rings=21):
    """An open cylinder along z (from z = 0 to ``length``), outward, labelled 0 (parent)."""
    import pyvista as pv

    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = np.linspace(0, length, rings)
    pts = np.array([[radius * np.cos(a), radius * np.sin(a), zz] for zz in z for a in t])
    tris = []
    for j in range(rings - 1):
        for i in range(n):
            a, b = j * n + i, j * n + (i + 1) % n
            c, d = a + n, b + n
            tris += [(a, b, d), (a, d, c)]
    mesh = pv.PolyData.from_regular_faces(pts, np.array(tris))
    mesh.cell_data["label"] = np.zeros(mesh.n_cells, int)
    return mesh


def _polygon_area(radius, n):
    return 0.5 * n * radius**2 * np.sin(2 * np.pi / n)


def test_murray_split_follows_the_cube_of_the_radius():
    """Radii 1, 1, 2: flows in the ratio 1 : 1 : 8 that sum to the inlet's."""
    q = murray_split(10.0, [1.0, 1.0, 2.0])
    np.testing.assert_allclose(q, [1.0, 1.0, 8.0], rtol=1e-12)


def test_windkessel_outlets_in_parallel_give_back_the_totals():
    """Split by area, the outlets' resistances in parallel are the total resistance and their
    compliances add up to the total; Rp is the proximal fraction of each; with the Murray split
    the steady flows P / R_i are Murray's."""
    areas = [4.0, 1.0, 0.5, 0.8]
    wk = windkessel(areas, 2.0e8, 1.0e-8, 0.1)
    r = np.array([w["R_proximal"] + w["R_distal"] for w in wk])
    assert np.isclose(1.0 / np.sum(1.0 / r), 2.0e8, rtol=1e-12)
    assert np.isclose(sum(w["C"] for w in wk), 1.0e-8, rtol=1e-12)
    assert all(np.isclose(w["R_proximal"], 0.1 * (w["R_proximal"] + w["R_distal"])) for w in wk)
    outlets = [{"name": f"o{i}", "id": 3 + i, "area_mm2": a} for i, a in enumerate(areas)]
    bc = boundary_conditions(outlets, split="murray")
    p = 93.0 * MMHG
    for o in bc["outlets"]:
        w = o["windkessel"]
        assert np.isclose(p / (w["R_proximal"] + w["R_distal"]), o["murray_flow"], rtol=1e-12)
    assert np.isclose(bc["inlet"]["flow"], 5.0e-3 / 60.0)
    assert flow_problems(bc) == []
    bc["outlets"][0]["murray_flow"] *= 1.01
    assert "sum to" in flow_problems(bc)[0]


def test_a_capped_cylinder_is_closed_planar_and_meshes_to_its_volume():
    """A cylinder of radius 5 and length 40 (a 64-gon in section): two flat caps of the 64-gon's
    area, a closed surface enclosing the prism's volume exactly, and a volume mesh at 2 mm whose
    tetrahedra are all positive, carry the three labels and fill the prism within 1 %. A flow
    extension of 2 radii (the end loop's mean radius, 5 mm) at each end adds 20 mm."""
    tube = _tube()
    capped = cap_whole_surface(tube, [], np.array([0.0, 0.0, -1.0]))
    names = [f.name for f in capped.faces]
    assert names == ["wall", "root", "descending"]
    root = capped.faces[1]
    assert np.allclose(root.center, [0, 0, 0], atol=1e-9)
    assert np.allclose(root.normal, [0, 0, -1], atol=1e-9)  # outward
    area = _polygon_area(5.0, 64)
    assert np.isclose(root.area, area, rtol=1e-9)
    s = capped.mesh
    pts, tris, ids = np.asarray(s.points), s.regular_faces, s.cell_data["CellEntityIds"]
    assert surface_problems(pts, tris, ids, [1, 2, 3]) == []
    from ssm_lib.cfd.checks import enclosed_volume

    assert np.isclose(enclosed_volume(pts, tris), area * 40.0, rtol=1e-9)
    vm = tetrahedralize(pts, tris, ids, 2.0)
    assert volume_problems(vm, [1, 2, 3], area * 40.0, volume_tolerance(2.0, 5.0)) == []
    assert (signed_volumes(vm.points, vm.tets) > 0).all()
    # the remeshed wall's chords cut inside the circle: a loss of about (h / r)^2 / 6 = 2.7 %
    loss = 1 - signed_volumes(vm.points, vm.tets).sum() / (area * 40.0)
    assert 0 < loss < (2.0 / 5.0) ** 2 / 6 + 0.005
    longer = cap_whole_surface(tube, [], np.array([0.0, 0.0, -1.0]), extension=2.0)
    m = longer.mesh
    assert np.isclose(
        enclosed_volume(m.points, m.regular_faces), area * (40.0 + 4 * 5.0), rtol=1e-9
    )
    assert (
        surface_problems(m.points, m.regular_faces, m.cell_data["CellEntityIds"], [1, 2, 3]) == []
    )


def test_boundary_layers_on_a_cylinder_are_shells_of_the_asked_heights():
    """Three prism layers (first 0.2 mm, growth 1.2: cumulative 0.2, 0.44, 0.728 mm) in a
    cylinder of radius 5 with flow extensions of 1 radius, at 2 mm. In closed form:

    - every prism node lies on one of the four cylinders r = 5 - h (0.02 mm: the remeshed
      wall's chords are 2 mm on a 5 mm radius, a sagitta of 0.1 mm between its nodes only);
    - the layers' volume is the shell's, pi (5^2 - 4.272^2) L over the 50 mm (3 %);
    - the mesh's boundary quadrilaterals are the layers' ends, in the two caps' planes;
    - tetrahedra and prisms together fill the capped prism (the chords' loss, as above), and
      every check passes, the caps' planarity included."""
    from ssm_lib.cfd.checks import enclosed_volume
    from ssm_lib.cfd.volume import layer_heights, prism_volumes

    heights = layer_heights(3, 0.2, 1.2)
    np.testing.assert_allclose(heights, [0.2, 0.44, 0.728], rtol=1e-12)
    capped = cap_whole_surface(_tube(), [], np.array([0.0, 0.0, -1.0]), extension=1.0)
    s = capped.mesh
    pts, tris, ids = np.asarray(s.points), s.regular_faces, s.cell_data["CellEntityIds"]
    vm = tetrahedralize(pts, tris, ids, 2.0, layers=3, first_layer=0.2)
    assert vm.layers == pytest.approx(tuple(heights))
    assert len(vm.prisms) > 0 and len(vm.tets) > 0
    r = np.linalg.norm(vm.points[np.unique(vm.prisms)][:, :2], axis=1)
    shells = 5.0 - np.array([0.0, *heights])
    assert np.abs(r[:, None] - shells[None]).min(axis=1).max() < 0.02
    worst, pvol = prism_volumes(vm.points, vm.prisms)
    assert (worst > 0).all()
    shell = np.pi * (5.0**2 - (5.0 - heights[-1]) ** 2) * 50.0
    assert abs(pvol.sum() / shell - 1) < 0.03
    z = vm.points[np.unique(vm.quads)][:, 2]
    assert set(np.unique(vm.quad_ids).tolist()) == {2, 3}
    assert np.allclose(np.sort(np.unique(np.round(z, 9))), [-5.0, 45.0])
    planes = {f.id: (f.center, f.normal) for f in capped.caps}
    volume = enclosed_volume(pts, tris)
    assert volume_problems(vm, [1, 2, 3], volume, volume_tolerance(2.0, 5.0), planes) == []
    grid = vm.to_grid()
    assert grid.n_cells == len(vm.tets) + len(vm.prisms) + len(vm.boundary) + len(vm.quads)
    cells = grid.compute_cell_sizes(length=False, area=False)["Volume"]
    # VTK splits a prism's warped quadrilaterals its own way: the same volume to 0.1 %
    total = signed_volumes(vm.points, vm.tets).sum() + pvol.sum()
    assert np.isclose(cells.sum(), total, rtol=1e-3)
    assert (cells[len(vm.tets) : len(vm.tets) + len(vm.prisms)] > 0).all()  # VTK's own order
    inverted = vm.prisms.copy()
    inverted[0] = inverted[0, [0, 2, 1, 3, 5, 4]]
    bad = VolumeMesh(
        vm.points, vm.tets, vm.boundary, vm.boundary_ids, inverted, vm.quads, vm.quad_ids
    )
    assert any("inverted" in p for p in volume_problems(bad, [1, 2, 3], volume))
    cut = VolumeMesh(
        vm.points, vm.tets, vm.boundary, vm.boundary_ids, vm.prisms, vm.quads[1:], vm.quad_ids[1:]
    )
    assert any("quadrilaterals" in p for p in volume_problems(cut, [1, 2, 3], volume))
    tilted = {2: (planes[2][0], np.array([0.0, 0.1, -1.0]) / np.sqrt(1.01)), 3: planes[3]}
    assert any("off its cap" in p for p in volume_problems(vm, [1, 2, 3], volume, 0.05, tilted))


def test_a_prism_the_cap_plane_move_inverts_sends_the_mesher_to_its_next_try(monkeypatch):
    """The layers' end faces are moved into the caps' planes after gmsh made the layers; where
    that move inverts a prism (at a cap's rim), :func:`tetrahedralize` must not keep the mesh
    (the case's own checks would then refuse the whole case) but go on to its next layered try,
    and say why. Here the first move is made to invert prisms, by swapping the positions of two
    neighbouring nodes of a layer's end face (a prism's edge, reversed); the second try's move
    is the real one. The kept mesh has the asked layers and every prism positive, and its notes
    name the first try's inverted prisms; with the real move alone there is one try."""
    import ssm_lib.cfd.volume as volume
    from ssm_lib.cfd.volume import prism_volumes

    real = volume._onto_cap_planes
    calls = []

    def first_move_inverts(pts, points, tris, labels, wall, boundary, ids, quads, quad_ids):
        moved = real(pts, points, tris, labels, wall, boundary, ids, quads, quad_ids)
        calls.append(len(calls))
        if len(calls) == 1:
            a, b = quads[0, 0], quads[0, 1]
            moved[[a, b]] = moved[[b, a]]
        return moved

    capped = cap_whole_surface(_tube(), [], np.array([0.0, 0.0, -1.0]), extension=1.0)
    s = capped.mesh
    pts, tris, ids = np.asarray(s.points), s.regular_faces, s.cell_data["CellEntityIds"]
    one = tetrahedralize(pts, tris, ids, 2.0, layers=3, first_layer=0.2)
    assert one.notes == []
    monkeypatch.setattr(volume, "_onto_cap_planes", first_move_inverts)
    vm = tetrahedralize(pts, tris, ids, 2.0, layers=3, first_layer=0.2)
    assert len(calls) == 2
    assert len(vm.notes) == 1
    assert "once the layers' end faces were put in the caps' planes" in vm.notes[0]
    assert int(vm.notes[0].split()[0]) >= 1
    assert vm.layers == pytest.approx(one.layers) and len(vm.layers) == 3
    assert (prism_volumes(vm.points, vm.prisms)[0] > 0).all()


def test_rounding_a_creased_wall_moves_the_crease_only_and_flattens_it():
    """A capped cylinder of radius 5 whose middle ring (z = 20 mm) is pulled in to 3.5 mm: a
    V-groove 1.5 mm deep between the rings 2 mm either side, a crease of 73.7 degrees between
    its triangles (36.9 degrees at its rims). :func:`soften_creases` at 45 degrees over 4 mm:

    - moves the groove's ring and the rings next to it (within 4 mm of its vertices) only, the
      caps and the rest of the wall not at all;
    - by symmetry, each moved ring stays a circle (its radius the same to 1e-9 mm);
    - rounds the crease below 45 degrees, keeps the groove inside the cylinder (its bottom
      between 3.5 and 5 mm) and moves no point more than the groove is deep;
    - changes the enclosed volume by less than the groove's own volume."""
    from ssm_lib.cfd.checks import enclosed_volume
    from ssm_lib.cfd.volume import soften_creases

    def capped(depth):
        tube = _tube()
        p = tube.points.copy()
        p[:, :2] *= (1.0 - depth / 5.0 * np.isclose(p[:, 2], 20.0))[:, None]
        tube.points = p
        s = cap_whole_surface(tube, [], np.array([0.0, 0.0, -1.0])).mesh
        return np.asarray(s.points), s.regular_faces, np.asarray(s.cell_data["CellEntityIds"])

    def crease(pts, tris, ids):  # the largest angle between two wall triangles, degrees
        n = np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        wall = np.flatnonzero(ids == 1)
        edges = {}
        for f in wall:
            for i, j in ((0, 1), (1, 2), (2, 0)):
                edges.setdefault(tuple(sorted((tris[f, i], tris[f, j]))), []).append(f)
        pairs = np.array([fs for fs in edges.values() if len(fs) == 2])
        cos = np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]])
        return np.degrees(np.arccos(np.clip(cos, -1, 1))).max()

    pts, tris, ids = capped(1.5)
    assert crease(pts, tris, ids) == pytest.approx(2 * np.degrees(np.arctan(1.5 / 2.0)), abs=0.1)
    soft, moved = soften_creases(pts, tris, ids, 1, 45.0, 4.0, 10)
    move = np.linalg.norm(soft - pts, axis=1)
    z = np.round(pts[move > 0, 2], 9)
    assert set(np.unique(z).tolist()) == {18.0, 20.0, 22.0} and moved == (move > 0).sum()
    assert (move[np.unique(tris[ids != 1])] == 0).all()  # the caps and their rims
    for ring in (18.0, 20.0, 22.0):
        r = np.linalg.norm(soft[np.isclose(pts[:, 2], ring), :2], axis=1)
        assert np.ptp(r) < 1e-9
    assert crease(soft, tris, ids) < 45.0
    bottom = np.linalg.norm(soft[np.isclose(pts[:, 2], 20.0), :2], axis=1)[0]
    assert 3.5 < bottom < 5.0 and move.max() < 1.5
    groove = enclosed_volume(*capped(0.0)[:2]) - enclosed_volume(pts, tris)
    assert abs(enclosed_volume(soft, tris) - enclosed_volume(pts, tris)) < groove


def test_the_checks_catch_broken_cases():
    """Each check fails on the defect it is for: an open cap, a missing label, a cap pushed off
    its plane, two tubes through each other, an inverted tetrahedron, a boundary not labelled."""
    capped = cap_whole_surface(_tube(), [], np.array([0.0, 0.0, -1.0]))
    s = capped.mesh
    pts, tris, ids = np.asarray(s.points).copy(), s.regular_faces, s.cell_data["CellEntityIds"]
    keep = ids != 3
    assert any("open edges" in p for p in surface_problems(pts, tris[keep], ids[keep], [1, 2, 3]))
    relabelled = np.where(ids == 3, 2, ids)
    assert any("face labels" in p for p in surface_problems(pts, tris, relabelled, [1, 2, 3]))
    bent = pts.copy()
    inner = np.unique(tris[ids == 2])
    bent[inner[-1], 2] += 0.5  # a cap point 0.5 mm off the plane z = 0
    assert any("not planar" in p for p in surface_problems(bent, tris, ids, [1, 2, 3]))
    other = _tube()
    other.rotate_y(90, point=(0, 0, 20), inplace=True)
    both = cap_whole_surface(other, [], np.array([-30.0, 0, 20])).mesh
    n = len(pts)
    crossing = surface_problems(
        np.vstack([pts, both.points]),
        np.vstack([tris, both.regular_faces + n]),
        np.concatenate([ids, both.cell_data["CellEntityIds"]]),
        [1, 2, 3],
    )
    assert any("cross" in p for p in crossing)
    vm = tetrahedralize(pts, tris, ids, 3.0)
    flipped = vm.tets.copy()
    flipped[0] = flipped[0, [1, 0, 2, 3]]
    bad = VolumeMesh(vm.points, flipped, vm.boundary, vm.boundary_ids)
    assert any("non-positive" in p for p in volume_problems(bad, [1, 2, 3], 1.0))
    cut = VolumeMesh(vm.points, vm.tets, vm.boundary[1:], vm.boundary_ids[1:])
    assert any("labelled boundary" in p for p in volume_problems(cut, [1, 2, 3], 1.0))


def test_draws_are_truncated_and_their_own():
    """Each weight lies within the limit; draw i of a seed is the same whoever draws it."""
    from ssm_lib.pipeline.steps.cases import draw_weights

    w = np.array([draw_weights(5, 1.5, 7, i) for i in range(400)])
    assert np.abs(w).max() <= 1.5
    assert w.std() < 1.0  # truncation at 1.5 sd narrows the spread (0.79 for a normal)
    assert np.array_equal(draw_weights(5, 1.5, 7, 123), w[123])
    assert not np.array_equal(draw_weights(5, 1.5, 8, 123), w[123])


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A whole-aorta model of the tube cohort with three straight head vessels, as one file."""
    from figure_fixtures import whole_inputs

    path = tmp_path_factory.mktemp("model") / "model.nc"
    whole_inputs(n_samples=5)["pca"].to_netcdf(path)
    return path


def test_two_sampled_cases_pass_every_check_read_back_from_their_files(model_file, tmp_path):
    """Two cases drawn from a whole-aorta model at 3 mm, re-checked from what was written: the
    capped surface closed, manifold, uncrossed, each label once and each cap planar; the volume
    mesh (tetrahedra and 3 prism layers) with every element positive, its boundary exactly the
    labelled faces 1-6, each cap face planar, its volume the surface's; the outlet flows summing
    to the inlet's; one STL per face; the weights those of the recorded draw."""
    import pyvista as pv
    import xarray as xr

    from ssm_lib.cli import main
    from ssm_lib.pipeline.steps.cases import draw_weights

    out = tmp_path / "cases"
    code = main(
        [
            "sample",
            str(model_file),
            "--n",
            "2",
            "--edge-size",
            "3",
            "--workers",
            "0",
            "--seed",
            "3",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads((out / "sample.json").read_text())
    assert len(summary["cases"]) == 2 and summary["drawn"] >= 2
    n_modes = int(xr.open_dataset(model_file).sizes["mode"])
    for name, rec in summary["cases"].items():
        folder = out / name
        case = json.loads((folder / "case.json").read_text())
        np.testing.assert_allclose(rec["weights_sd"], draw_weights(n_modes, 3.0, 3, rec["draw"]))
        assert case["cell_entity_ids"] == {
            "wall": 1,
            "root": 2,
            "descending": 3,
            "BCA": 4,
            "LCCA": 5,
            "LSA": 6,
        }
        surf = pv.read(folder / "surface.vtp")
        ids = surf.cell_data["CellEntityIds"]
        assert surface_problems(surf.points, surf.regular_faces, ids, range(1, 7)) == []
        grid = pv.read(folder / "mesh.vtu")
        cells, kind = grid.cells_dict, grid.celltypes
        entity = grid.cell_data["CellEntityIds"]
        none = np.zeros((0, 6), int)
        vm = VolumeMesh(
            grid.points,
            cells[pv.CellType.TETRA],
            cells[pv.CellType.TRIANGLE],
            entity[kind == pv.CellType.TRIANGLE],
            cells.get(pv.CellType.WEDGE, none),
            cells.get(pv.CellType.QUAD, none[:, :4]),
            entity[kind == pv.CellType.QUAD],
        )
        mesh = case["mesh"]
        assert mesh["boundary_layers_asked"] == 3 and len(vm.prisms) == mesh["prisms"]
        # 3 layers, or none and why: at 3 mm the tube model's vessels are a few edges round, and
        # gmsh's remeshed triangles there can lie 60-80 degrees off the surface they remesh
        if mesh["boundary_layers"] == 0:
            assert len(vm.prisms) == 0 and mesh["mesher_attempts_failed"]
        else:
            assert mesh["boundary_layers"] == 3 and len(vm.prisms) > 0 and len(vm.quads) > 0
        # the wall was meshed as given (no point moved), or rounded at its creases, and then
        # the second layered try is the one kept and says how far it moved the wall
        rounded = any("creases rounded" in n for n in mesh["mesher_attempts_failed"])
        if mesh["wall_rounded_points"] == 0:
            assert mesh["wall_rounded_max_mm"] == 0.0
        else:
            assert 0 < mesh["wall_rounded_max_mm"] < 3.0 and not rounded
            assert "smoothed normals" in mesh["mesher_attempts_failed"][0]
        assert (entity[np.isin(kind, [pv.CellType.TETRA, pv.CellType.WEDGE])] == 0).all()
        from ssm_lib.cfd.checks import enclosed_volume

        volume = enclosed_volume(surf.points, surf.regular_faces)
        inlet_r = case["faces"][1]["equivalent_radius_mm"]
        planes = {f["id"]: (f["center_mm"], f["normal"]) for f in case["faces"][1:]}
        tolerance = volume_tolerance(3.0, inlet_r)
        # every element positive, the free faces exactly the labelled triangles and
        # quadrilaterals, labels 1-6, every cap face in its plane, the volume the surface's
        assert volume_problems(vm, range(1, 7), volume, tolerance, planes) == []
        assert set(np.unique(vm.quad_ids)) <= set(range(2, 7))  # the layers end in the caps
        bc = case["boundary_conditions"]
        assert flow_problems(bc) == []
        assert [o["id"] for o in bc["outlets"]] == [3, 4, 5, 6]
        assert case["mesh"]["tetrahedra"] == len(vm.tets)
        for face in case["faces"]:
            stl = pv.read(folder / f"{face['name']}.stl")
            assert stl.n_cells == int((ids == face["id"]).sum())
    assert not list(out.glob(".*partial"))
    again = main(["sample", str(model_file), "--n", "1", "--workers", "0", "--out", str(out)])
    assert again == 2  # never into a folder that holds cases


def test_a_refused_case_leaves_nothing_behind(model_file, tmp_path):
    """A slot with no open end is refused at the caps, an end left uncapped by the surface
    check, each with the case's name and the reason; neither the case folder nor its partial
    folder is left."""
    import xarray as xr

    from ssm_lib.cfd.case import CaseRefused, make_case
    from ssm_lib.shape.generate import whole_mesh
    from ssm_lib.shape.model import ShapeModel

    ds = xr.load_dataset(model_file)
    model = ShapeModel.from_dataset(ds)
    values = model.generate(np.zeros((1, 1)))[0]
    whole = whole_mesh(
        values,
        ds["grid_faces"].values,
        int(ds.attrs["n_xi"]),
        model.n_parent_,
        ["BCA", "LCCA", "LSA"],
        int(ds.attrs["vessel_k"]),
    )
    root = values[0, :3]
    with pytest.raises(CaseRefused, match=r"case_x: caps: .*no open end for XX"):
        make_case(whole, ["BCA", "LCCA", "LSA", "XX"], root, tmp_path / "case_x", edge_size=3)
    with pytest.raises(CaseRefused, match=r"case_y: surface: \d+ open edges after capping"):
        make_case(whole, ["BCA", "LCCA"], root, tmp_path / "case_y", edge_size=3)  # LSA left open
    assert list(tmp_path.iterdir()) == []


def test_the_case_picture_shows_every_cap():
    """The picture of a capped cylinder looks at its caps: the outlet's colour is in the rendered
    panels (above the legend), as lit (a shade s c of its colour c, s in 0.4-1.2), in more than
    a token number of pixels; the inlet's black and the wall's grey are not told apart from
    the wall's shading, so only the coloured outlet is checked."""
    from ssm_lib.viz.fig_cases import FACE_COLOURS, case_picture

    capped = cap_whole_surface(_tube(), [], np.array([0.0, 0.0, -1.0]))
    faces = [f.as_dict() for f in capped.faces]
    img = case_picture(capped.mesh, faces).astype(float)
    panels = img[: int(img.shape[0] * 0.8)].reshape(-1, 3)
    k = [f["name"] for f in faces].index("descending")
    c = np.array([int(FACE_COLOURS[k][i : i + 2], 16) for i in (1, 3, 5)], float)
    shade = np.clip(panels @ c / (c @ c), 0.4, 1.2)
    near = np.abs(panels - shade[:, None] * c).max(axis=1) < 25
    assert near.sum() > 2000, int(near.sum())  # the cap: a disc about 150 px across


def test_unique_triples_is_numpys_unique_of_sorted_rows():
    """The int64-key shortcut of the volume checks gives numpy's answer: the same sorted rows in
    the same order, the same counts (random triples with repeats, in any vertex order)."""
    from ssm_lib.cfd.checks import _unique_triples

    rng = np.random.default_rng(3)
    f = rng.integers(0, 40, size=(5000, 3))
    f = np.concatenate([f, f[:700, ::-1]])
    u, c = _unique_triples(f, return_counts=True)
    ref_u, ref_c = np.unique(np.sort(f, axis=1), axis=0, return_counts=True)
    assert np.array_equal(u, ref_u) and np.array_equal(c, ref_c)


def test_rejections_of_one_kind_are_counted_together():
    """The counting key drops the details: numbers, lists of rings and what follows the kind."""
    from ssm_lib.pipeline.steps.cases import rejection_reason

    a = "[cases] case_0007: implausible shape: self-intersection between rings 0, 7, 10 (eta 0-0.7) and the next ring: they cross"
    b = "[cases] case_0015: implausible shape: self-intersection between ring 32 (eta 0.323) and the next ring: they cross"
    assert (
        rejection_reason(a)
        == rejection_reason(b)
        == ("implausible shape: self-intersection between rings N")
    )
    c = "[cases] case_0012: implausible shape: self-intersection at rings 2, 4, 6, ... (10 rings) (eta 0.02-0.9): the ring crosses itself"
    assert rejection_reason(c) == "implausible shape: self-intersection at rings N"
    assert rejection_reason("[cases] case_0004: surface: cap 6 is not planar: 0.591 mm") == (
        "surface: cap N is not planar"
    )
    assert rejection_reason("[cases] case_0001: implausible shape: whole surface: 2 pieces") == (
        "implausible shape: whole surface"
    )


def _bandwidth(cells: np.ndarray) -> int:
    """The largest gap between two point indices of one cell: the half-bandwidth of the
    matrix a solver assembles over these cells."""
    return int((cells.max(axis=1) - cells.min(axis=1)).max())


def _as_coordinates(points: np.ndarray, cells: np.ndarray) -> list:
    """Each cell as the set of its points' coordinates: a mesh, whatever its numbering."""
    return [frozenset(map(tuple, points[c].tolist())) for c in cells]


def test_renumbering_keeps_the_mesh_and_narrows_its_band():
    """A box of 30 x 4 x 4 grid points cut into tetrahedra (scipy's Delaunay), numbered at
    random. The reverse Cuthill-McKee numbering keeps every tetrahedron and every labelled
    boundary triangle (as sets of coordinates, each with its label), and narrows the band to a
    few of the box's 30 cross-sections of 16 points: at most 5 of them (80; it takes 70, its
    levels run diagonally across the box, and the grid's own numbering 21), where the random
    numbering spans about all 480 points. Each kind of cell ends sorted by its lowest point."""
    from scipy.spatial import Delaunay

    from ssm_lib.cfd.volume import locality_order

    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(4.0), np.arange(4.0), indexing="ij"), -1)
    points = g.reshape(-1, 3)
    tets = Delaunay(points).simplices
    rng = np.random.default_rng(0)
    shuffle = rng.permutation(len(points))  # new index of each grid point
    at = np.empty_like(shuffle)
    at[shuffle] = np.arange(len(points))
    points, tets = points[at], shuffle[tets]
    faces = np.sort(np.concatenate([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]],
                                    tets[:, [1, 2, 3]]]), axis=1)  # fmt: skip
    faces, count = np.unique(faces, axis=0, return_counts=True)
    boundary = faces[count == 1]  # on the box's surface: in one tetrahedron only
    ids = np.where(points[boundary][:, :, 0].max(axis=1) == 0.0, 2, 1).astype(np.int32)
    assert _bandwidth(tets) > 400

    vm = VolumeMesh(points, tets, boundary, ids)
    out = vm.renumbered()
    assert set(_as_coordinates(out.points, out.tets)) == set(_as_coordinates(points, tets))
    assert len(out.tets) == len(tets)
    labelled = set(zip(_as_coordinates(out.points, out.boundary), out.boundary_ids.tolist()))
    assert len(labelled) == len(boundary) and {i for _, i in labelled} == {1, 2}
    assert labelled == set(zip(_as_coordinates(points, boundary), ids.tolist()))
    assert _bandwidth(out.tets) <= 5 * 16
    assert (np.diff(out.tets.min(axis=1)) >= 0).all()
    assert (np.diff(out.boundary.min(axis=1)) >= 0).all()
    order = locality_order(len(points), [tets])
    assert sorted(order.tolist()) == list(range(len(points)))  # a permutation
