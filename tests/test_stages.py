"""The stage notebooks after the cohort, run by papermill into a temporary registry on a small
synthetic cohort (one run for the module), each entry checked against what the stage promises."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.centerline import dataset_to_centerlines
from ssm_lib.dataset import dataset_to_meshes, dataset_to_ostium_loops
from ssm_lib.mesh import boundary_loops, faces_array
from ssm_lib.parameterize import flipped_triangles
from ssm_lib.pipeline import resolve_parameters, run
from ssm_lib.registry import Registry
from ssm_lib.stages import STAGES

N = 3  # synth_000..002: normal arches, three ostia each


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    reg = Registry(root / "registry")
    params = resolve_parameters({"cohort": {"n_synthetic": N}})
    result = run(params, registry=reg, until="scale", workers=2, reports=root / "reports",
                 log=lambda *_: None, progress=False)
    return reg, result, root


def test_every_stage_ran_and_registered(pipeline):
    """Each stage up to scale ran once, took its inputs from this run, lost no sample, and
    left its executed notebook as HTML in reports/."""
    reg, result, root = pipeline
    assert [(s, state) for s, _, state in result] == [
        (s, "ran") for s in ("cohort", "parent", "parameterize", "branches", "scale")]
    ids = {s: i for s, i, _ in result}
    assert reg.entry("scale", "latest").inputs == {k: ids[k] for k in
                                                   ("parent", "parameterize", "branches")}
    for s in ids:
        meta = reg.entry(s, ids[s]).meta
        assert len(meta["samples"]) == N and meta["failed"] == {}, (s, meta["failed"])
        html = root / "reports" / STAGES[s].notebook.replace(".ipynb", ".html")
        assert html.stat().st_size > 10_000, html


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
    """branches: every loop maps onto the filled parent exactly (distance 0: the same points),
    its (xi, eta) are those of its vertices, and BCA, LCCA, LSA follow each other along eta."""
    reg, _, _ = pipeline
    ds = reg.entry("branches", "latest").open_dataset("loops")
    meshes = dataset_to_meshes(reg.entry("parameterize", "latest").open_dataset("data"))
    assert float(ds["loop_distance"].max()) < 1e-9
    off = np.concatenate([[0], np.cumsum(ds["loop_count"].values)])
    by_sample: dict[str, list] = {}
    for k, lp in enumerate(dataset_to_ostium_loops(ds)):
        m = meshes[lp.sample]
        assert np.allclose(ds["loop_xi"].values[off[k]:off[k + 1]], m["xi"][lp.vertices])
        by_sample.setdefault(lp.sample, []).append((lp.branch, m["eta"][lp.vertices].mean()))
    for rows in by_sample.values():
        assert [b for b, _ in sorted(rows, key=lambda r: r[1])] == ["BCA", "LCCA", "LSA"]


def test_scaling_gives_every_sample_the_mean_length(pipeline):
    """scale: each sample's centerline is now the cohort mean length; the meshes and loops
    scaled by the same factor; (xi, eta) unchanged."""
    reg, _, _ = pipeline
    ds = reg.entry("scale", "latest").open_dataset("data")
    before = ds["length_before"].values
    assert np.allclose(ds["length_after"].values, before.mean())
    scaled = dataset_to_centerlines(reg.entry("scale", "latest").open_dataset("centerlines"))
    for sid, cl in scaled.items():
        assert cl.abscissa[-1] == pytest.approx(before.mean(), rel=1e-3)
    param = dataset_to_meshes(reg.entry("parameterize", "latest").open_dataset("data"))
    for k, (sid, m) in enumerate(dataset_to_meshes(ds).items()):
        assert np.array_equal(m["xi"], param[sid]["xi"])
        ratio = np.ptp(m.points, axis=0) / np.ptp(param[sid].points, axis=0)
        assert np.allclose(ratio, ds["scale_factor"].values[k])
