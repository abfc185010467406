"""What the stage notebooks call instead of doing it in their cells: grouping loops per sample,
the per-sample jobs, the ostium landmarks, the parameter lists, the model's fit and evaluation
(the bent-tube fixtures of the figures, no registry)."""

from __future__ import annotations

import json

import dask
import numpy as np
import pytest
import xarray as xr
from figure_fixtures import cohort_inputs

from ssm_lib.geometry.centerline import Centerline
from ssm_lib.io.dataset import (
    OstiumLoop,
    centerlines_to_dataset,
    dataset_to_dense,
    dataset_to_meshes,
    ostium_loops_to_dataset,
)
from ssm_lib.pipeline.steps.branches import branches_jobs, loops_by_sample, loops_in_plane
from ssm_lib.pipeline.steps.generate import sd_weights
from ssm_lib.pipeline.steps.gsdf import gsdf_jobs
from ssm_lib.pipeline.steps.pca import fit_shape_model, model_dataset, model_evaluation
from ssm_lib.pipeline.steps.reconstruct import kept_mode_counts
from ssm_lib.pipeline.steps.remesh import (
    CohortRows,
    Remeshed,
    landmarks_table,
    remesh_datasets,
    remesh_job,
    remesh_jobs,
    sample_landmarks,
)
from ssm_lib.pipeline.steps.scale import scale_inputs


@pytest.fixture(scope="module")
def tubes():
    return cohort_inputs(n_samples=3, n_xi=16, n_eta=20)


def _loops(*rows):
    return ostium_loops_to_dataset(
        [OstiumLoop(s, b, np.arange(k), np.full((k, 3), float(k))) for s, b, k in rows]
    )


def test_loops_are_grouped_by_sample_in_loop_order():
    """Loops of a ragged dataset, grouped per sample in their order; with samples given, only
    those, each present (no loops: an empty list)."""
    ds = _loops(("a", "BCA", 3), ("b", "BCA", 4), ("a", "LSA", 5))
    grouped = loops_by_sample(ds)
    assert list(grouped) == ["a", "b"]
    assert [(lp.branch, len(lp.vertices)) for lp in grouped["a"]] == [("BCA", 3), ("LSA", 5)]
    only = loops_by_sample(ds, ["b", "c"])
    assert list(only) == ["b", "c"] and only["c"] == []
    assert [lp.branch for lp in only["b"]] == ["BCA"]


def test_branch_and_gsdf_jobs_carry_each_samples_loops(tubes):
    """Stage 03's job per mesh: its (branch, points) pairs; stage 06's: its OstiumLoops and the
    method; a mesh with no loop gets an empty list, not a missing key."""
    meshes = dataset_to_meshes(tubes["gsdf"])
    loops = _loops(*[(s, b, 4) for s in list(meshes)[:2] for b in ("BCA", "LCCA")])
    jobs = branches_jobs(meshes, loops)
    assert list(jobs) == list(meshes)
    first = list(meshes)[0]
    sid, mesh, pairs = jobs[first]
    assert sid == first and mesh is meshes[first]
    assert [b for b, _ in pairs] == ["BCA", "LCCA"] and pairs[0][1].shape == (4, 3)
    assert jobs[list(meshes)[2]][2] == []
    g = gsdf_jobs(meshes, loops, "heat", 2)
    assert [lp.branch for lp in g[first][2]] == ["BCA", "LCCA"]
    assert g[first][3:] == ("heat", 2) and g[list(meshes)[2]][2] == []


def test_loops_in_plane_unwraps_xi_across_the_seam():
    """A loop whose vertices sit on both sides of xi = +-pi is drawn in one piece: its xi are
    unwrapped (no jump of about 2 pi between neighbours), its eta those of its vertices."""
    import pyvista as pv

    mesh = pv.PolyData(np.zeros((4, 3)))
    mesh.point_data["xi"] = np.array([3.0, 3.1, -3.1, -3.0])
    mesh.point_data["eta"] = np.array([0.1, 0.2, 0.3, 0.4])
    ((branch, (xi, eta)),) = loops_in_plane({"s": [("BCA", np.arange(4), None)]}, {"s": mesh})["s"]
    assert branch == "BCA" and np.all(np.abs(np.diff(xi)) < 0.5)
    assert eta.tolist() == [0.1, 0.2, 0.3, 0.4]


def test_scale_inputs_keep_the_samples_with_loops(tubes):
    """Stage 04 scales the parameterized parents that have ostium loops, with their centerline
    and length; a sample whose loops were not mapped is left out of all three."""
    param = tubes["parameterize"].copy()
    ids = [str(s) for s in param["sample"].values]
    param["centerline_length"] = ("sample", np.array([300.0, 310.0, 320.0]))
    loops = _loops((ids[0], "BCA", 3), (ids[2], "BCA", 3))
    cls = centerlines_to_dataset(
        {
            s: Centerline(
                np.c_[np.zeros(3), np.zeros(3), np.arange(3.0)], np.ones(3), np.arange(3.0)
            )
            for s in ids
        }
    )
    meshes, centerlines, lengths = scale_inputs(param, loops, cls)
    assert list(meshes) == list(centerlines) == list(lengths) == [ids[0], ids[2]]
    assert lengths == {ids[0]: 300.0, ids[2]: 320.0}


def test_landmarks_of_a_cohort_and_a_sample_without_ostium(tubes):
    """landmarks=ostia: each sample's ostium landmarks and the cohort's mean (circular in xi);
    a sample with no ostium fails alone with its reason and gets no job; landmarks=none gives
    none; another value is an error that lists both."""
    meshes = dataset_to_meshes(tubes["gsdf"])
    ids = list(meshes)
    bare = meshes[ids[1]].copy()
    bare.point_data["membership"] = np.ones(bare.n_points, dtype=np.int8)
    meshes[ids[1]] = bare
    own, target, failed = sample_landmarks(meshes, "ostia")
    assert list(own) == [ids[0], ids[2]] and list(failed) == [ids[1]]
    assert "no ostium to take landmarks from" in failed[ids[1]]
    assert target[1] == pytest.approx((own[ids[0]][1] + own[ids[2]][1]) / 2)
    table = landmarks_table(own, target)
    assert list(table.index) == [ids[0], ids[2]] and "cohort xi" in table
    jobs = remesh_jobs(meshes, 16, 20, target, failed)
    assert list(jobs) == [ids[0], ids[2]] and jobs[ids[0]][2:] == (16, 20, target)
    assert sample_landmarks(meshes, "none") == ({}, None, {})
    assert landmarks_table({}, None).empty
    with pytest.raises(ValueError, match="landmarks='ostium': write ostia .* or none"):
        sample_landmarks(meshes, "ostium")


def test_remesh_datasets_hold_every_remeshed_sample(tubes, tmp_path):
    """Stage 07's dataset from its results spooled to disk as they arrive: shape(sample,
    vertex, feature) on the grid in the jobs' order (a sample that failed leaves no gap), each
    sample's distance to its parent, the parameters in the attrs; the cohort array is lazy, one
    chunk per sample read back from the spool (the kernel never holds the cohort), and written
    to netCDF gives the values put; a closed spool can no longer be read."""
    meshes = dataset_to_meshes(tubes["gsdf"])
    ids = list(meshes)[:3]
    done = {s: remesh_job((s, meshes[s], 8, 10, None)) for s in ids}
    rows = CohortRows(ids, 8, 10)
    kept = {}
    for s in (ids[2], ids[0]):  # in the order they complete; ids[1] "failed"
        kept[s] = rows.put(s, Remeshed(done[s].values, done[s].max_distance))
    kept = {s: kept[s] for s in ids if s in kept}  # map_samples returns the jobs' order
    ds = remesh_datasets(rows, kept, 8, 10, {"n_xi": 8, "n_eta": 10, "landmarks": "none"})["data"]
    assert ds["shape"].shape == (2, 80, 4)
    assert list(ds["sample"].values) == [ids[0], ids[2]]
    np.testing.assert_array_equal(ds["shape"].values[1], done[ids[2]].values)
    np.testing.assert_array_equal(ds["shape"].values[0], done[ids[0]].values)
    assert ds["shape"].chunks == ((1, 1), (80,), (4,))  # lazy: one sample per chunk
    path = tmp_path / "remesh.nc"
    with dask.config.set(scheduler="synchronous"):
        ds.to_netcdf(path, engine="netcdf4")
    np.testing.assert_array_equal(xr.load_dataset(path)["shape"].values[1], done[ids[2]].values)
    assert ds["max_surface_distance"].values.tolist() == [done[s].max_distance for s in kept]
    assert json.loads(ds.attrs["parameters"]) == {"n_xi": 8, "n_eta": 10, "landmarks": "none"}
    with pytest.raises(ValueError, match=r"\[remesh\] .*: values of shape \(80, 4\), expected"):
        CohortRows(ids, 9, 10).put(ids[0], Remeshed(done[ids[0]].values, 0.0))
    with pytest.raises(KeyError, match="no values were kept"):
        rows.rows([ids[1]])
    rows.close()
    with pytest.raises(ValueError):  # the file is gone with it
        rows.sample(ids[0])


@pytest.mark.parametrize(
    "text, n, expected",
    [
        ("1,2,3,5,10", 4, [1, 2, 3, 4]),
        (" 3, 1,,3 ", 7, [1, 3, 7]),
        ("0", 2, [0, 2]),
        ("", 5, [5]),
    ],
)
def test_kept_mode_counts(text, n, expected):
    """keep_shapes as mode counts: sorted, no repeats, all modes always, none beyond them."""
    assert kept_mode_counts(text, n) == expected


@pytest.mark.parametrize("text", ["1;2", "two", "1,-1"])
def test_kept_mode_counts_refuses_what_is_not_a_count(text):
    with pytest.raises(ValueError, match=r"\[reconstruct\] keep_shapes="):
        kept_mode_counts(text, 5)


def test_sd_weights():
    """sd_values as weights in standard deviations, in the order given; text that is not a
    list of numbers is an error saying how to write it."""
    assert sd_weights("-2,-1,0,1,2") == [-2.0, -1.0, 0.0, 1.0, 2.0]
    assert sd_weights(" 1.5 , -0.5,") == [1.5, -0.5]
    with pytest.raises(ValueError, match=r"\[generate\] sd_values='1 2'.*e.g. -2,-1,0,1,2"):
        sd_weights("1 2")
    with pytest.raises(ValueError, match="at least one weight"):
        sd_weights(" , ")


def test_model_fit_evaluation_and_dataset(tubes):
    """Stage 09: the model of the aligned cohort with the stage's parameters, its evaluation
    (with 2 shapes, a note instead: leave-one-out needs 3), its dataset with the grid and the
    parameters; a single sample is an error that says a model needs 2."""
    aligned = tubes["align"]
    dense = dataset_to_dense(aligned)
    model = fit_shape_model(dense, gsdf_weight=0.5, n_components=0, seed=0)
    assert model.n_components_ == 2 and model.gsdf_weight == 0.5
    ev = model_evaluation(model, dense.shape, n_samples=5)
    assert set(ev.data_vars) >= {"compactness", "generalization", "specificity"}
    small = model_evaluation(model, dense.shape[:2])
    assert not small.data_vars and "fewer than 3 samples" in small.attrs["note"]
    ds = model_dataset(model, dense, aligned.attrs, {"gsdf_weight": 0.5})
    assert int(ds.attrs["n_xi"]) == 16 and "grid_faces" in ds
    assert json.loads(ds.attrs["parameters"]) == {"gsdf_weight": 0.5}
    one = dataset_to_dense(aligned.isel(sample=[0]))
    with pytest.raises(ValueError, match=r"\[pca\] a shape model needs at least 2 samples"):
        fit_shape_model(one)
    assert isinstance(ev, xr.Dataset)


def test_model_shapes_read_a_lazy_cohort_into_one_matrix(tmp_path):
    """Stage 09's data matrix from the aligned cohort opened lazily (read one sample at a
    time): each kept sample's grid rows, then k rows (x, y, z, radius) per vessel slot every
    sample has, exactly as from the cohort in memory; a sample without vessels is dropped with
    its reason, a slot one sample lacks is left out."""
    import xarray as xr

    from ssm_lib.pipeline.parts import netcdf_encoding
    from ssm_lib.pipeline.steps.pca import model_shapes
    from ssm_lib.pipeline.steps.remesh import remeshed_dataset

    rng = np.random.default_rng(0)
    ids = ["a", "b", "c", "d"]
    values = {s: rng.normal(size=(8 * 5, 4)) for s in ids}
    ds = remeshed_dataset(values, 8, 5)
    ds.to_netcdf(tmp_path / "align.nc", engine="netcdf4", encoding=netcdf_encoding(ds))
    k, have = 3, ["a", "c", "d"]  # "b": stage 05 refused it
    present = np.ones((3, 2), dtype=bool)
    present[1, 1] = False  # "c" has no second vessel: the slot is left out
    vessels = xr.Dataset(
        {
            "points": (("sample", "branch", "point", "xyz"), rng.normal(size=(3, 2, k, 3))),
            "radius": (("sample", "branch", "point"), rng.uniform(1, 2, (3, 2, k))),
            "present": (("sample", "branch"), present),
        },
        coords={"sample": have, "branch": ["bca", "lsa"]},
    )
    with xr.open_dataset(tmp_path / "align.nc", engine="netcdf4") as lazy:
        shapes = model_shapes(dataset_to_dense(lazy, lazy=True), vessels)
    eager = model_shapes(dataset_to_dense(ds), vessels)
    assert shapes.sample_ids == have and shapes.slots == ["bca"] and shapes.k == k
    assert list(shapes.dropped) == ["b"]
    np.testing.assert_array_equal(shapes.X, eager.X)
    v = vessels.sel(branch="bca")
    for j, s in enumerate(have):
        np.testing.assert_array_equal(shapes.X[j, :40], values[s])
        np.testing.assert_array_equal(shapes.X[j, 40:, :3], v["points"].sel(sample=s).values)
        np.testing.assert_array_equal(shapes.X[j, 40:, 3], v["radius"].sel(sample=s).values)
