"""Tests of ssm_lib.io.dataset: meshes, ostium loops and dense arrays <-> xarray Datasets."""

import numpy as np
import pytest
import pyvista as pv
import xarray as xr

from ssm_lib.io.dataset import (
    OstiumLoop,
    dataset_to_dense,
    dataset_to_meshes,
    dataset_to_ostium_loops,
    dense_to_dataset,
    get_provenance,
    meshes_to_dataset,
    ostium_loops_to_dataset,
    set_provenance,
)


def _mesh(res: int, seed: int) -> pv.PolyData:
    rng = np.random.default_rng(seed)
    m = pv.Sphere(radius=10.0 + seed, theta_resolution=res, phi_resolution=res)
    m = pv.PolyData(m.points.astype(np.float64), m.faces)  # drop generated normals
    m.point_data["gsdf"] = rng.normal(size=m.n_points)
    m.point_data["membership"] = rng.integers(0, 4, size=m.n_points).astype(np.int32)
    m.point_data["vec"] = rng.normal(size=(m.n_points, 3))
    m.point_data["inside"] = rng.random(m.n_points) > 0.5
    m.cell_data["quality"] = rng.random(m.n_cells).astype(np.float32)
    m.field_data["source"] = f"synthetic sphere {seed}"
    return m


@pytest.fixture
def meshes():
    return {"synth_b": _mesh(5, 1), "synth_a": _mesh(8, 2), "0063_1001": _mesh(11, 3)}


def _assert_meshes_equal(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for sid in a:
        ma, mb = a[sid], b[sid]
        np.testing.assert_array_equal(np.asarray(ma.points), np.asarray(mb.points))
        np.testing.assert_array_equal(ma.regular_faces, mb.regular_faces)
        assert sorted(ma.point_data.keys()) == sorted(mb.point_data.keys())
        assert sorted(ma.cell_data.keys()) == sorted(mb.cell_data.keys())
        for n in ma.point_data.keys():
            assert ma.point_data[n].dtype == mb.point_data[n].dtype, n
            np.testing.assert_array_equal(ma.point_data[n], mb.point_data[n])
        for n in ma.cell_data.keys():
            assert ma.cell_data[n].dtype == mb.cell_data[n].dtype, n
            np.testing.assert_array_equal(ma.cell_data[n], mb.cell_data[n])
        assert str(mb.field_data["source"]) == str(ma.field_data["source"])


def test_ragged_round_trip_exact(meshes):
    """3 meshes of different sizes with point and cell fields survive the round trip exactly,
    in sample order, with CF ragged-array metadata."""
    ds = meshes_to_dataset(meshes, attrs={"stage": "cohort", "grid": {"n": 3}})
    assert list(ds["sample"].values) == ["synth_b", "synth_a", "0063_1001"]
    assert ds["point_count"].attrs["sample_dimension"] == "point"
    assert ds["face_count"].attrs["sample_dimension"] == "face"
    assert ds["points"].dims == ("point", "xyz") and ds["points"].dtype == np.float64
    assert ds["points"].attrs["units"] == "mm"
    assert ds["vec"].dims == ("point", "vec_component")
    assert ds["quality"].dims == ("face",)
    assert ds.sizes["point"] == sum(m.n_points for m in meshes.values())
    # indices are within each sample
    off = int(ds["face_count"][0])
    assert int(ds["faces"][off : off + int(ds["face_count"][1])].max()) < int(ds["point_count"][1])
    assert get_provenance(ds, "grid") == {"n": 3}
    _assert_meshes_equal(meshes, dataset_to_meshes(ds))
    assert list(dataset_to_meshes(ds, samples=["synth_a"])) == ["synth_a"]


def test_netcdf_round_trip(meshes, tmp_path):
    """A mesh dataset merged with ostium loops, written with engine netcdf4 and read back,
    gives identical datasets, meshes and loops."""
    loops = [
        OstiumLoop("synth_b", "bct", np.array([0, 1, 2]), np.zeros((3, 3))),
        OstiumLoop("synth_a", "lsa", np.array([5, 6, 7, 8]), np.ones((4, 3))),
    ]
    ds = xr.merge(
        [meshes_to_dataset(meshes), ostium_loops_to_dataset(loops)], combine_attrs="no_conflicts"
    )
    path = tmp_path / "data.nc"
    ds.to_netcdf(path, engine="netcdf4")
    with xr.open_dataset(path, engine="netcdf4") as back:
        back = back.load()
    xr.testing.assert_identical(ds, back)
    _assert_meshes_equal(meshes, dataset_to_meshes(back))
    got = dataset_to_ostium_loops(back)
    assert [(lp.sample, lp.branch) for lp in got] == [("synth_b", "bct"), ("synth_a", "lsa")]
    for a, b in zip(loops, got):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.points, b.points)


def test_ostium_loops_round_trip_without_points():
    """Loops given as plain (sample, branch, vertices) tuples round-trip; loop_count is a CF
    count variable."""
    ds = ostium_loops_to_dataset([("s1", "bct", [3, 4, 5]), ("s1", "lcca", [9, 8])])
    assert ds["loop_count"].attrs["sample_dimension"] == "loop_point"
    assert "loop_points" not in ds
    got = dataset_to_ostium_loops(ds)
    assert [list(lp.vertices) for lp in got] == [[3, 4, 5], [9, 8]]
    assert got[1].points is None


def test_dense_round_trip(tmp_path):
    """shape(sample, vertex, feature) with xi/eta coords and grid faces round-trips, also via
    netCDF."""
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(3, 12, 4))
    xi, eta = np.meshgrid(np.arange(4) / 4, np.linspace(0, 1, 3))
    faces = np.array([[0, 1, 4], [1, 5, 4]])
    ds = dense_to_dataset(
        arr,
        ["a", "b", "c"],
        coords={"xi": xi.ravel(), "eta": eta.ravel()},
        grid_faces=faces,
        attrs={"n_xi": 4, "n_eta": 3},
    )
    assert ds["shape"].dims == ("sample", "vertex", "feature")
    assert list(ds["feature"].values) == ["x", "y", "z", "gsdf"]
    ds.to_netcdf(tmp_path / "d.nc", engine="netcdf4")
    with xr.open_dataset(tmp_path / "d.nc", engine="netcdf4") as back:
        back = back.load()
    for d in (ds, back):
        dense = dataset_to_dense(d)
        np.testing.assert_array_equal(dense.shape, arr)
        assert dense.sample_ids == ["a", "b", "c"]
        assert dense.features == ["x", "y", "z", "gsdf"]
        np.testing.assert_array_equal(dense.coords["xi"], xi.ravel())
        np.testing.assert_array_equal(dense.grid_faces, faces)
        assert dense.attrs["n_xi"] == 4


def test_non_triangle_mesh_names_sample(meshes):
    """A mesh with quads (or lines) is refused with an error naming the sample."""
    quad = pv.Plane(i_resolution=2, j_resolution=2)
    with pytest.raises(ValueError, match="'bad_quads'.*triangulate"):
        meshes_to_dataset({"ok": meshes["synth_a"], "bad_quads": quad})
    lines = pv.Line()
    with pytest.raises(ValueError, match="'bad_line'"):
        meshes_to_dataset({"bad_line": lines})


def test_missing_field_names_both_samples(meshes):
    """A point field present in one mesh but not another is an error naming both samples."""
    del meshes["synth_a"].point_data["gsdf"]
    with pytest.raises(ValueError, match="'gsdf'.*'synth_b'.*'synth_a'"):
        meshes_to_dataset(meshes)


def test_provenance_canonical_json():
    """Provenance is stored as canonical JSON (sorted keys, no whitespace) and decoded back."""
    ds = xr.Dataset()
    set_provenance(ds, "parameters", {"b": (1, 2), "a": 0.1})
    assert ds.attrs["parameters"] == '{"a":0.1,"b":[1,2]}'
    assert get_provenance(ds, "parameters") == {"a": 0.1, "b": [1, 2]}
    assert get_provenance(ds, "absent") is None
