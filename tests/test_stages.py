"""The whole pipeline, stage notebooks run by papermill into a temporary registry on a small
synthetic cohort (one run for the module), each entry checked against what the stage promises."""

from __future__ import annotations

import json
import re

import nbformat
import numpy as np
import pytest

from ssm_lib.geometry.mesh import boundary_loops, faces_array
from ssm_lib.geometry.parameterize import flipped_triangles
from ssm_lib.io.dataset import (
    dataset_to_centerlines,
    dataset_to_meshes,
    dataset_to_ostium_loops,
)
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import resolve_parameters, run
from ssm_lib.pipeline.stages import STAGE_NAMES, STAGES

# every test here reads the one run of all 13 notebooks (minutes)
pytestmark = pytest.mark.slow

N = 3  # synth_000..002: normal arches, three ostia each


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    reg = Registry(root / "registry")
    # the cases stage at a coarse size: the CFD cases' own checks are in test_cases.py
    params = resolve_parameters({"cohort": {"n_synthetic": N}, "cases": {"edge_size": 3.0}})
    result = run(
        params,
        registry=reg,
        workers=2,
        reports=root / "reports",
        log=lambda *_: None,
        progress=False,
    )
    return reg, result, root


def test_every_stage_ran_and_registered(pipeline):
    """Every stage ran once, took its inputs from this run, lost no sample, and left its
    executed notebook as HTML in reports/."""
    reg, result, root = pipeline
    assert [(s, state) for s, _, state in result] == [(s, "ran") for s in STAGE_NAMES]
    ids = {s: i for s, i, _ in result}
    assert reg.entry("scale", "latest").inputs == {
        k: ids[k] for k in ("parent", "parameterize", "branches", "cohort")
    }
    for s in ids:
        meta = reg.entry(s, ids[s]).meta
        if s not in ("generate", "figures", "cases"):  # shapes, figures and cases, not samples
            assert len(meta["samples"]) == N and meta["failed"] == {}, (s, meta["failed"])
        html = root / "reports" / STAGES[s].path.with_suffix(".html").name
        assert html.stat().st_size > 10_000, html


def test_pca_entry_reads_the_cohort_of_its_run(pipeline):
    """pca reads the synthetic truth from the cohort: the entry's inputs are this run's align
    and cohort entries, so its lineage reaches the cohort directly, and the known factors
    table came from that entry."""
    reg, result, _ = pipeline
    ids = {s: i for s, i, _ in result}
    e = reg.entry("pca", ids["pca"])
    assert e.inputs == {"align": ids["align"], "cohort": ids["cohort"]}
    assert ("cohort", ids["cohort"]) in [tuple(k) for k in reg.lineage("pca", ids["pca"])]
    executed = nbformat.read(e.path / "notebook.ipynb", as_version=4)
    outputs = json.dumps([c.get("outputs", []) for c in executed.cells])
    assert "ascending_length" in outputs and "no known factors" not in outputs


def test_parent_entry_holds_parent_holes_loops_and_centerlines(pipeline):
    """parent: the filled parent is a cylinder (2 open ends) that shares the wall's points with
    the parent with holes (2 + 3 open boundaries); 3 named loops per sample lie on those holes;
    the patch flags exactly the added points."""
    reg, _, _ = pipeline
    e = reg.entry("parent", "latest")
    filled = dataset_to_meshes(e.open_dataset("data"))
    holes = dataset_to_meshes(e.open_dataset("holes"))
    loops = dataset_to_ostium_loops(e.open_dataset("loops"))
    cls = dataset_to_centerlines(e.open_dataset("centerlines"))
    for sid in filled:
        f, h = filled[sid], holes[sid]
        assert len(boundary_loops(f)) == 2 and len(boundary_loops(h)) == 5
        assert np.allclose(f.points[: h.n_points], h.points)
        assert np.flatnonzero(f["patch"]).min() == h.n_points
        mine = [lp for lp in loops if lp.sample == sid]
        assert [lp.branch for lp in mine] == ["BCA", "LCCA", "LSA"]
        for lp in mine:
            assert np.allclose(h.points[lp.vertices], lp.points)
        assert 250 < cls[sid].abscissa[-1] < 400  # the synthetic parents are about 300 mm


def test_vessels_follow_the_true_branches(pipeline):
    """vessels: (sample, branch, point) = (3, BCA/LCCA/LSA, 24); every vessel runs the 40 mm
    maximum (the synthetic branches are longer); taken back to the cohort's frame (the scale
    stage's factor and origin undone), each centerline lies within 0.5 mm of the true branch
    centerline on average and its radii within 0.5 mm of the true radius."""
    from ssm_lib.pipeline.steps.vessels import dataset_to_vessels
    from ssm_lib.synthetic.truth import vessel_errors

    reg, _, _ = pipeline
    ds = reg.entry("vessels", "latest").open_dataset("data")
    assert dict(ds.sizes) == {"sample": N, "branch": 3, "point": 24, "xyz": 3}
    assert ds["branch"].values.tolist() == ["BCA", "LCCA", "LSA"]
    assert ds["present"].values.all() and (ds["stop"].values == "max_length").all()
    scale = reg.entry("scale", "latest").open_dataset("data")
    factor = dict(zip(map(str, scale["sample"].values), scale["scale_factor"].values))
    origin = dict(zip(map(str, scale["sample"].values), scale["scale_origin"].values))
    expected = 40.0 * np.array([factor[s] for s in ds["sample"].values])[:, None]
    np.testing.assert_allclose(ds["length"].values, np.broadcast_to(expected, (N, 3)))

    own = {
        s: {b: v.scaled(1.0 / factor[s], origin[s]) for b, v in vs.items()}
        for s, vs in dataset_to_vessels(ds).items()
    }
    errors = vessel_errors(own, reg.entry("cohort", "latest").open_dataset("truth"))
    assert len(errors) == 3 * N
    assert errors["centerline mean mm"].max() <= 0.5, errors
    assert errors["radius error mm"].max() <= 0.5, errors


def test_the_whole_aorta_model_and_its_surfaces(pipeline):
    """pca models the parent grid and the three vessels (24 points each: 72 rows after the
    grid's) and reports each block; with all modes every training sample's whole surface lies
    within 0.5 mm (mean symmetric distance) of its own input mesh cut to the same ends, and
    each tube's seam is measured against the model's GSDF zero contour; every generated shape has its whole surface, manifold with 5 open ends and no crossing
    triangles, or says what is wrong with it."""
    import json

    import pyvista as pv

    reg, _, root = pipeline
    model_ds = reg.entry("pca", "latest").open_dataset("data")
    assert json.loads(model_ds.attrs["vessel_slots"]) == ["BCA", "LCCA", "LSA"]
    assert int(model_ds.attrs["vessel_points"]) == 72
    blocks = reg.entry("pca", "latest").open_dataset("blocks")
    np.testing.assert_allclose(blocks["variance_explained"].isel(n_modes=-1), 1.0, atol=1e-6)
    whole = reg.entry("reconstruct", "latest").open_dataset("whole")
    assert float(whole["surface_mean"].max()) <= 0.5, whole["surface_mean"].values
    assert np.isfinite(whole["ostium_hausdorff"].values).all()
    figure = root / "reports" / "figures" / "whole_modes.png"  # the whole aorta along PC 1-3
    assert figure.is_file() and figure.stat().st_size > 50_000
    gen = reg.entry("generate", "latest")
    ds = gen.open_dataset("data")
    for name, files, problems in zip(
        ds["shape"].values, ds["files"].values, ds["problems"].values, strict=True
    ):
        assert f"shapes/{name}_whole.vtp" in str(files).split()
        m = pv.read(gen.path / "shapes" / f"{name}_whole.vtp")
        assert set(np.unique(m.cell_data["label"])) == {0, 1, 2, 3}
        assert m.points.dtype == np.float32  # written in VTK's default precision
        assert "whole surface" not in str(problems), (name, problems)


def test_each_tube_leaves_the_parent_at_its_ostium(pipeline):
    """Where each tube leaves the parent, the whole surface's seam lies within 1.5 mm
    (Hausdorff) of the model's GSDF zero contour (issue 13's bound; a lofted vessel meets the
    parent on the contour itself, so the seam is the contour to rounding)."""
    reg, _, _ = pipeline
    whole = reg.entry("reconstruct", "latest").open_dataset("whole")
    assert float(whole["ostium_hausdorff"].max()) <= 1.5, whole["ostium_hausdorff"].values


def test_parameterization_has_no_fold_and_spans_the_strip(pipeline):
    """parameterize: 0 folded triangles recorded and recomputed; eta is 0 on the inlet loop and
    1 on the outlet loop; xi covers [-pi, pi)."""
    reg, _, _ = pipeline
    ds = reg.entry("parameterize", "latest").open_dataset("data")
    assert ds["flipped_triangles"].values.tolist() == [0] * N
    for sid, m in dataset_to_meshes(ds).items():
        xi, eta = np.asarray(m["xi"]), np.asarray(m["eta"])
        assert not flipped_triangles(faces_array(m), xi, eta).any(), sid
        ends = sorted(boundary_loops(m), key=lambda lp: eta[lp.point_ids].mean())
        assert np.abs(eta[ends[0].point_ids]).max() < 1e-9
        assert np.abs(eta[ends[1].point_ids] - 1).max() < 1e-9
        assert xi.min() >= -np.pi and xi.max() < np.pi and np.ptp(xi) > 6.2


def test_branch_loops_carry_xi_eta_in_order_along_the_arch(pipeline):
    """branches: every loop maps onto the filled parent's own points (to the registry's
    rounding of the mesh, 2**-24 of a coordinate: under 2e-5 mm on a 200 mm aorta, where the
    loops' few points are stored exactly), its (xi, eta) are those of its vertices, and BCA,
    LCCA, LSA follow each other along eta."""
    reg, _, _ = pipeline
    ds = reg.entry("branches", "latest").open_dataset("loops")
    meshes = dataset_to_meshes(reg.entry("parameterize", "latest").open_dataset("data"))
    assert float(ds["loop_distance"].max()) < 2e-5
    off = np.concatenate([[0], np.cumsum(ds["loop_count"].values)])
    by_sample: dict[str, list] = {}
    for k, lp in enumerate(dataset_to_ostium_loops(ds)):
        m = meshes[lp.sample]
        assert np.allclose(ds["loop_xi"].values[off[k] : off[k + 1]], m["xi"][lp.vertices])
        by_sample.setdefault(lp.sample, []).append((lp.branch, m["eta"][lp.vertices].mean()))
    for rows in by_sample.values():
        assert [b for b, _ in sorted(rows, key=lambda r: r[1])] == ["BCA", "LCCA", "LSA"]


def test_scaling_to_the_cohort_mean_pools_the_lengths_the_workers_read(pipeline):
    """scale with length_mm = 0 (the thesis's cohort mean): the target is the mean of the
    parameterized samples' centerline lengths, which the workers read from their parts, and
    every sample is scaled to it. (The module's other tests keep reading the default entry.)"""
    reg, _, _ = pipeline
    default = reg.resolve("scale", "latest")
    params = resolve_parameters({"cohort": {"n_synthetic": N}, "scale": {"length_mm": 0}})
    try:
        run(
            params,
            registry=reg,
            until="scale",
            workers=0,
            reports=None,
            log=lambda *_: None,
            progress=False,
        )
        ds = reg.entry("scale", "latest").open_dataset("data")
    finally:
        reg.set_ref("scale", "latest", default)
    lengths = reg.entry("parameterize", "latest").open_dataset("data")["centerline_length"]
    assert ds.attrs["target_length_mm"] == pytest.approx(float(lengths.mean()), rel=1e-12)
    np.testing.assert_allclose(ds["length_after"].values, float(lengths.mean()), rtol=1e-3)


def test_scaling_gives_every_sample_the_reference_length(pipeline):
    """scale: each sample's centerline is now the synthetic cohort's reference length (300 mm,
    "auto"); the meshes and loops scaled by the same factor; (xi, eta) unchanged."""
    reg, _, _ = pipeline
    ds = reg.entry("scale", "latest").open_dataset("data")
    assert ds.attrs["target_length_mm"] == 300.0
    assert np.allclose(ds["length_after"].values, 300.0)
    np.testing.assert_allclose(ds["scale_factor"].values, 300.0 / ds["length_before"].values)
    scaled = dataset_to_centerlines(reg.entry("scale", "latest").open_dataset("centerlines"))
    for cl in scaled.values():
        assert cl.abscissa[-1] == pytest.approx(300.0, rel=1e-3)
    param = dataset_to_meshes(reg.entry("parameterize", "latest").open_dataset("data"))
    for k, (sid, m) in enumerate(dataset_to_meshes(ds).items()):
        assert np.array_equal(m["xi"], param[sid]["xi"])
        ratio = np.ptp(m.points, axis=0) / np.ptp(param[sid].points, axis=0)
        assert np.allclose(ratio, ds["scale_factor"].values[k])


def test_gsdf_has_one_negative_region_per_ostium(pipeline):
    """gsdf: gsdf = membership x gdf, with as many negative regions as ostia in every sample,
    negative on the filled patches and positive far from the ostia."""
    reg, _, _ = pipeline
    ds = reg.entry("gsdf", "latest").open_dataset("data")
    assert ds["negative_regions"].values.tolist() == ds["ostia"].values.tolist() == [3] * N
    for m in dataset_to_meshes(ds).values():
        g, mem, gdf = (np.asarray(m[k]) for k in ("gsdf", "membership", "gdf"))
        assert np.allclose(g, mem * gdf)
        assert (g[np.asarray(m["patch"]) > 0] < 0).all()
        assert (g[np.asarray(m["eta"]) < 0.1] > 0).all()


def test_remeshed_points_lie_on_their_parents_and_rings_close(pipeline):
    """remesh: every sample on the same 100 x 100 grid, every node found (no NaN), within 1e-6
    mm of its parent surface; the first ring is the inlet loop (eta = 0), closed."""
    reg, _, _ = pipeline
    ds = reg.entry("remesh", "latest").open_dataset("data")
    assert ds["shape"].shape == (N, 100 * 100, 4) and np.isfinite(ds["shape"].values).all()
    assert float(ds["max_surface_distance"].max()) < 1e-6
    assert np.allclose(ds["eta"].values[:100], 0.0)


def test_model_is_orthonormal_sorted_and_reconstructs_exactly(pipeline):
    """align/pca/reconstruct: GPA converged; explained variance ratios sorted, summing to at
    most 1; with all modes every aligned sample comes back (error below 1e-4 mm: the model is
    stored to float32's precision, 2**-24 of each mode's values, which on the demo's 24 aortas
    rebuilds them within 4e-6 mm)."""
    reg, _, _ = pipeline
    aligned = reg.entry("align", "latest").open_dataset("data")
    assert bool(aligned.attrs["gpa_converged"])
    model = reg.entry("pca", "latest").open_dataset("data")
    r = model["explained_variance_ratio"].values
    assert np.all(np.diff(r) <= 1e-12) and r.sum() <= 1 + 1e-9
    recon = reg.entry("reconstruct", "latest").open_dataset("data")
    assert float(recon["error_max"].isel(n_modes=-1).max()) < 1e-4
    assert float(recon["error_mean"].isel(n_modes=0).mean()) > float(
        recon["error_mean"].isel(n_modes=1).mean()
    )


def test_generated_shapes_are_meshes_with_ostia(pipeline):
    """generate: every shape along the first modes is a VTP with its gsdf, its ostium contours
    a VTP of polylines; the mean shape is plausible."""
    import pyvista as pv

    reg, _, _ = pipeline
    e = reg.entry("generate", "latest")
    ds = e.open_dataset("data")
    for files in ds["files"].values:  # the parent grid, its ostia (then the whole surface)
        mesh_file, contour_file = (e.path / f for f in str(files).split()[:2])
        mesh = pv.read(mesh_file)
        assert mesh.n_points == 100 * 100 and "gsdf" in mesh.point_data
        assert pv.read(contour_file).n_lines > 0
    mean = ds.sel(shape=[s for s in ds["shape"].values if "+0p0" in str(s)][0])
    assert int(mean["plausible"]) == 1


def test_figures_and_explorer_are_published(pipeline):
    """figures/explorer: the figures' index in reports/figures links every PNG made there; the
    explorer is one HTML file in reports/ with plotly inlined (no network)."""
    _, _, root = pipeline
    folder = root / "reports" / "figures"
    index = (folder / "index.html").read_text()
    pngs = sorted(p.name for p in folder.glob("*.png"))
    assert len(pngs) >= 20
    assert all(name in index for name in pngs)
    html = (root / "reports" / "explorer.html").read_text()
    assert "Plotly" in html and len(html) > 3_000_000  # plotly.js itself is in the file
    assert not re.search(r"<script[^>]+src=[\"']https?:", html)  # and nothing is fetched


def test_gsdf_sign_agrees_with_the_true_branch_labels(pipeline):
    """gsdf against the synthetic truth: a wall vertex of the parent takes the true label of
    the nearest vertex of the original aorta (parent or a branch), a patch vertex lies in a
    true ostium; of the vertices further than one edge length (2 mm here) from an ostium
    loop, at least 99.5 % have the sign the truth gives (+ on the parent, - in an ostium)."""
    from scipy.spatial import cKDTree

    reg, _, _ = pipeline
    cohort = dataset_to_meshes(reg.entry("cohort", "latest").open_dataset("data"))
    param = dataset_to_meshes(reg.entry("parameterize", "latest").open_dataset("data"))
    gsdf = dataset_to_meshes(reg.entry("gsdf", "latest").open_dataset("data"))
    for sid, m in gsdf.items():
        orig = cohort[sid]
        _, k = cKDTree(np.asarray(orig.points)).query(np.asarray(param[sid].points))
        true_inside = (np.asarray(orig["label"])[k] != 0) | (np.asarray(m["patch"]) > 0)
        far = np.asarray(m["gdf"]) > 2.0
        right = (np.asarray(m["gsdf"]) < 0) == true_inside
        assert right[far].mean() >= 0.995, (sid, right[far].mean())


def test_the_cases_stage_wrote_its_cases(pipeline):
    """cases: the entry holds the n cases its dataset lists, each a whole case folder (surface,
    one STL per face, volume mesh, case.json) and no partial folder; draws that were rejected
    are listed with their reasons."""
    import json

    reg, result, root = pipeline
    entry = reg.entry("cases", "latest")
    ds = entry.open_dataset("data")
    n = int(entry.meta["parameters"]["n"])
    assert ds.sizes["case"] == n == len(entry.meta["samples"])
    folder = entry.path / "cases"
    for name in ds["case"].values:
        files = {p.name for p in (folder / str(name)).iterdir()}
        assert {"surface.vtp", "mesh.vtu", "case.json", "wall.stl", "root.stl"} <= files
        case = json.loads((folder / str(name) / "case.json").read_text())
        assert case["mesh"]["tetrahedra"] == int(ds["tetrahedra"].sel(case=name))
        assert case["mesh"]["min_volume_mm3"] > 0
    assert not list(folder.glob(".*"))
    assert int(ds.attrs["drawn"]) == n + len(json.loads(ds.attrs["rejected"]))


def test_a_left_out_sample_projected_into_a_model_of_the_others(pipeline, tmp_path):
    """`ssm project` on the synthetic cohort, leave-one-out: synth_000's mesh, written to a
    file and run through the model's own stages (00-08), is placed in a model of the other two
    samples. (a) Its shape is the one GPA made of it, within 2e-5 mm (mean point distance after
    a rigid fit: the same stages ran on the same mesh, here in memory and there through the
    registry's rounding, 2**-24 of a coordinate per stage; measured 4e-6). (b) Its reconstruction
    errors with 0 and 1 modes are the leave-one-out generalization's for that sample, within
    0.1 % (measured 2e-7 relative): the two differ only in where the shape sits, a rigid fit to
    the others' mean here and the GPA of all three there. The CLI writes a `project` entry with
    its report."""
    from sklearn.base import clone

    from ssm_lib import synthetic
    from ssm_lib.cli import main
    from ssm_lib.io.dataset import dataset_to_dense
    from ssm_lib.io.mesh_files import write_mesh
    from ssm_lib.pipeline.project import model_context, place, shape_of_mesh
    from ssm_lib.pipeline.steps.pca import shapes_of_model
    from ssm_lib.shape.align import proper_rotation
    from ssm_lib.shape.evaluation import generalization

    reg, _, _ = pipeline
    ctx = model_context(reg)
    al = reg.entry("align", "latest")
    shapes = shapes_of_model(
        reg.entry("pca", "latest").open_dataset("data"),
        dataset_to_dense(al.open_dataset("data")),
        al.open_dataset("vessels") if "vessels" in al.datasets() else None,
    )
    i = shapes.sample_ids.index("synth_000")
    params = synthetic.cohort_params(N, seed=0, ends="open")[0]
    mesh = synthetic.make_aorta(params, "synth_000").to_polydata()
    path = write_mesh(mesh, tmp_path / "synth_000.vtp")
    full = ctx.model
    ctx.model = clone(full).set_params(n_components=None).fit(np.delete(shapes.X, i, axis=0))
    x, info = shape_of_mesh(path, ctx)
    assert info["sample"] == "synth_000"
    a, b = x[:, :3] - x[:, :3].mean(0), shapes.X[i, :, :3] - shapes.X[i, :, :3].mean(0)
    gap = np.linalg.norm(a @ proper_rotation(a, b) - b, axis=1).mean()
    # the new mesh goes through the stages in memory, the cohort's through the registry, which
    # stores each stage's mesh to 2**-24 of a coordinate: a few um at most after 7 stages
    assert gap < 2e-5, gap
    pl = place(ctx.model, x, "synth_000", n_modes=1)
    loo = generalization(shapes.X, 1, model=full, samples=[i]).values[0]
    mean_error = np.linalg.norm(ctx.model.mean_[:, :3] - shapes.X[i, :, :3], axis=1).mean()
    assert pl.errors[0] == pytest.approx(mean_error, rel=1e-3)
    assert pl.errors[1] == pytest.approx(loo[0], rel=1e-3)
    assert main(["project", str(path), "--registry", str(reg.root)]) == 0
    (eid,) = reg.ids("project")
    assert (reg.entry_path("project", eid) / "report.html").stat().st_size > 10_000
    assert reg.entry("project", eid).open_dataset("data").attrs["sample"] == "synth_000"


def test_the_metrics_entry_measures_every_sample(pipeline):
    """metrics: every sample has its morphometrics in its own mm, in plausible ranges for the
    synthetic arches (normal ones: three ostia, no bovine trunk; a descending tortuosity of 1
    to 1.3; ostia 5 to 60 mm apart; a positive arch height and width), and each metric's
    correlation with the modes lies in [-1, 1] (or is NaN for a constant one)."""
    reg, _, _ = pipeline
    e = reg.entry("metrics", "latest")
    v = e.open_dataset("data")["value"].to_pandas()
    assert sorted(v.index) == [f"synth_{i:03d}" for i in range(N)]
    assert (v["bovine"] == 0).all()
    assert v["descending_tortuosity"].between(1.0, 1.3).all()
    assert (
        v["bca_lcca_spacing_mm"].between(5, 60).all()
        and v["lcca_lsa_spacing_mm"].between(5, 60).all()
    )
    assert (v["arch_height_mm"] > 0).all() and (v["arch_width_mm"] > 0).all()
    assert v["ascending_max_diameter_mm"].between(15, 60).all()
    r = e.open_dataset("correlation")["r"].values
    assert np.all(np.isnan(r) | (np.abs(r) <= 1 + 1e-12))
