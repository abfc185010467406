"""Per-sample parts (ssm_lib.pipeline.parts): a cohort dataset assembled from one-sample
datasets is the dataset written for the whole cohort at once; stored parts are checked on every
read, and a changed byte is never read as data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from ssm_lib.geometry.ostium import OstiumLoop
from ssm_lib.io.dataset import meshes_to_dataset, ostium_loops_to_dataset, set_provenance
from ssm_lib.pipeline.parts import (
    ROUNDED_ATTR,
    ROUNDED_BITS,
    ROUNDED_SIZE,
    CorruptPartError,
    PartStore,
    concat_parts,
    sample_key,
    stage_salt,
)


def _meshes():
    import pyvista as pv

    a = pv.Sphere(theta_resolution=8, phi_resolution=6).triangulate()
    b = pv.Cylinder(resolution=10).triangulate().clean()
    a.clear_data()
    b.clear_data()
    a.point_data["xi"] = np.linspace(0, 1, a.n_points)
    b.point_data["xi"] = np.linspace(1, 2, b.n_points)
    return {"s1": a, "s2": b}


def _build(meshes: dict) -> xr.Dataset:
    """A stage-like dataset: ragged meshes, a per-sample scalar, per-sample notes (a JSON
    object keyed by sample) and attributes shared by every sample."""
    ds = meshes_to_dataset(meshes)
    ds["factor"] = ("sample", np.array([0.5 * m.n_points for m in meshes.values()]))
    set_provenance(ds, "notes", {s: [f"{m.n_points} points"] for s, m in meshes.items()})
    ds.attrs["title"] = "a test stage"
    return ds


def test_the_assembled_parts_are_the_whole_cohort_dataset():
    """Ragged points and faces, point fields, per-sample variables, the xyz coordinate and
    the per-sample notes: assembling each sample's own dataset gives the cohort's."""
    meshes = _meshes()
    whole = _build(meshes)
    parts = [_build({s: m}) for s, m in meshes.items()]
    xr.testing.assert_identical(concat_parts(parts), whole)
    assert json.loads(concat_parts(parts).attrs["notes"]) == json.loads(whole.attrs["notes"])


def test_loops_with_no_loop_for_one_sample_assemble():
    """A sample with no ostium loop adds nothing along the loop dimensions."""
    rows = [OstiumLoop("s1", "BCA", np.arange(4), np.zeros((4, 3)))]
    whole = ostium_loops_to_dataset(rows)
    parts = [ostium_loops_to_dataset(rows), ostium_loops_to_dataset([])]
    assembled = concat_parts(parts)
    assert assembled.sizes["loop"] == 1 and assembled.sizes["loop_point"] == 4
    np.testing.assert_array_equal(assembled["loop_vertex"], whole["loop_vertex"])


def test_slots_one_sample_lacks_are_filled_not_refused():
    """A labelled dimension that is not per sample (the vessels' branch slots) is put on the
    union of the samples' labels, NaN / False where a sample has no such slot."""

    def one(sample, branches):
        n = len(branches)
        return xr.Dataset(
            {
                "length": (("sample", "branch"), np.ones((1, n))),
                "present": (("sample", "branch"), np.ones((1, n), bool)),
            },
            coords={"sample": [sample], "branch": np.array(branches, dtype=object)},
        )

    ds = concat_parts([one("a", ["BCA", "LCCA", "LSA"]), one("b", ["BCA", "LCCA", "ARCH4", "LSA"])])
    assert list(ds["branch"].values) == ["BCA", "LCCA", "ARCH4", "LSA"]
    assert ds["present"].dtype == bool
    assert ds["present"].values.tolist() == [[True, True, False, True], [True] * 4]
    assert np.isnan(ds["length"].values[0, 2])


def test_parts_that_disagree_on_a_shared_value_are_refused():
    """A variable that is not per sample, or an attribute that is not a JSON object, must be
    the same in every part: assembling otherwise would silently keep the first."""
    a = xr.Dataset({"v": ("sample", [1.0])}, coords={"sample": ["a"]}, attrs={"target": 300.0})
    b = xr.Dataset({"v": ("sample", [2.0])}, coords={"sample": ["b"]}, attrs={"target": 250.0})
    with pytest.raises(ValueError, match="attribute 'target'"):
        concat_parts([a, b])
    # JSON objects are merged only when each sample has its own keys (notes by sample), never
    # when they are one record that differs (the parameters a part was made with)
    a.attrs = {"parameters": '{"n":3}'}
    b.attrs = {"parameters": '{"n":4}'}
    with pytest.raises(ValueError, match="attribute 'parameters'"):
        concat_parts([a, b])


def test_keys_depend_on_exactly_what_the_sample_depends_on():
    """The same stage, parameters, code and input keys give the same key; any one changed
    gives another."""
    salt = stage_salt("parent", {"proximal_mm": 45.0}, "code1")
    k = sample_key(salt, "s1", {"cohort": "abc"})
    again = stage_salt("parent", {"proximal_mm": 45.0}, "code1")
    assert k == sample_key(again, "s1", {"cohort": "abc"})
    others = {
        sample_key(stage_salt("parent", {"proximal_mm": 30.0}, "code1"), "s1", {"cohort": "abc"}),
        sample_key(stage_salt("parent", {"proximal_mm": 45.0}, "code2"), "s1", {"cohort": "abc"}),
        sample_key(salt, "s2", {"cohort": "abc"}),
        sample_key(salt, "s1", {"cohort": "abd"}),
    }
    assert k not in others and len(others) == 4


def test_a_stored_part_is_checked_on_read(tmp_path):
    """A part reads back as written; after one changed byte it is not valid (its sample is
    computed again), reading it raises, and writing it again replaces it."""
    store = PartStore(tmp_path)
    key = sample_key("salt", "s1", {})
    ds = _build({"s1": _meshes()["s1"]})
    digest = store.write("parent", key, "s1", {"data": ds})
    xr.testing.assert_identical(store.read("parent", key, "data", digest), ds)
    assert store.valid("parent", key)
    f = store.path("parent", key) / "data.nc"
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    assert not store.valid("parent", key)
    with pytest.raises(CorruptPartError, match="data.nc changed"):
        store.read("parent", key, "data")
    store.write("parent", key, "s1", {"data": ds})
    assert store.valid("parent", key)
    assert list((tmp_path / "samples" / ".corrupt").iterdir())  # set aside, not deleted


def test_a_mesh_that_another_of_its_part_extends_is_stored_as_its_leading_rows(tmp_path):
    """The parent with its holes is the first points and faces of the parent with the holes
    filled: stored after it, it keeps only what differs (its counts and title), reads back
    identical, and its part is corrupt once the dataset it is rows of is gone. A dataset
    that is not a head of an earlier one is stored whole."""
    import pyvista as pv

    holes = pv.Sphere(theta_resolution=40, phi_resolution=30).triangulate()
    holes.clear_data()
    cap = pv.Disc(center=(0, 0, 2), inner=0, outer=0.4, c_res=12).triangulate()
    filled = holes.merge(cap, merge_points=False)  # holes' points and faces come first
    data = meshes_to_dataset({"s1": filled})
    data["patch"] = ("point", (np.arange(filled.n_points) >= holes.n_points).astype("i1"))
    data.attrs["title"] = "filled"
    with_holes = meshes_to_dataset({"s1": holes})
    with_holes.attrs["title"] = "with holes"
    other = meshes_to_dataset({"s1": pv.Cube().triangulate()})
    store = PartStore(tmp_path)
    key = sample_key("salt", "s1", {})
    digest = store.write("parent", key, "s1", {"data": data, "holes": with_holes, "x": other})
    rec = store.record("parent", key)
    assert set(rec["heads"]) == {"holes"} and rec["heads"]["holes"]["of"] == "data"
    with xr.open_dataset(store.path("parent", key) / "holes.nc") as own:
        assert "points" not in own and "faces" not in own
    xr.testing.assert_identical(store.read("parent", key, "holes", digest), with_holes)
    xr.testing.assert_identical(store.read("parent", key, "x", digest), other)
    assert store.read("parent", key, "holes").attrs["title"] == "with holes"
    (store.path("parent", key) / "data.nc").unlink()
    with pytest.raises(CorruptPartError):
        store.read("parent", key, "holes")


def test_a_scaled_mesh_is_stored_as_its_factor_and_origin(tmp_path):
    """Stage 04's mesh is its input's points scaled about an origin: its part stores the
    factor and the origin, not the points, and reads back bit for bit; points that are not
    exactly that scaling (one moved by 1e-9 mm) are stored, as the store rounds them."""
    import pyvista as pv

    from ssm_lib.geometry.scale import scale_mesh
    from ssm_lib.pipeline.parts import SampleInputs

    mesh = pv.Sphere(theta_resolution=40, phi_resolution=30).triangulate()
    mesh.clear_data()
    store = PartStore(tmp_path)
    k0 = sample_key("salt0", "s1", {})
    d0 = store.write("parameterize", k0, "s1", {"data": meshes_to_dataset({"s1": mesh})})
    origin, factor = np.array([0.1, -0.2, 0.3]), 1.0371
    for moved in (False, True):
        inputs = SampleInputs(tmp_path, "s1", {"parameterize": (k0, d0)})
        base = inputs.load("parameterize")
        scaled = scale_mesh(mesh, factor, origin)
        if moved:
            scaled.points[7] += 1e-9
        ds = meshes_to_dataset({"s1": scaled})
        ds["scale_factor"] = ("sample", [factor])
        ds["scale_origin"] = (("sample", "xyz"), origin[None])
        assert ds["faces"].identical(base["faces"])
        key = sample_key(f"salt{moved}", "s1", {"parameterize": k0})
        digest = store.write("scale", key, "s1", {"data": ds}, inputs.bases({"data": ds}))
        with xr.open_dataset(store.path("scale", key) / "data.nc") as own:
            assert ("points" in own) == moved and "faces" not in own
        back = store.read("scale", key, "data", digest)
        if moved:  # stored: rounded to ROUNDED_BITS significant bits
            xr.testing.assert_allclose(back, ds, rtol=2.0**-ROUNDED_BITS, atol=0)
            assert back.attrs == ds.attrs and back["points"].attrs == ds["points"].attrs
        else:
            xr.testing.assert_identical(back, ds)
            assert np.array_equal(back["points"].values, ds["points"].values)


def test_a_part_that_extends_its_input_stores_only_its_change(tmp_path):
    """A stage that adds a field to its input's mesh (and leaves out one of its variables)
    stores only the new field, reads back identical to the whole dataset, keeps the left-out
    variable out, and is invalid once its base changes."""
    import pyvista as pv

    from ssm_lib.pipeline.parts import SampleInputs

    store = PartStore(tmp_path)
    mesh = pv.Sphere(theta_resolution=40, phi_resolution=30).triangulate()  # > MIN_SPARED
    mesh.clear_data()
    upstream = _build({"s1": mesh})
    k0 = sample_key("salt0", "s1", {})
    d0 = store.write("parameterize", k0, "s1", {"data": upstream})
    inputs = SampleInputs(tmp_path, "s1", {"parameterize": (k0, d0)})
    later = inputs.load("parameterize").drop_vars("factor")
    # float32 values: the store's rounding (ROUNDED_BITS) leaves them as they are
    later["gsdf"] = ("point", np.linspace(-1, 1, mesh.n_points).astype(np.float32).astype(float))
    k1 = sample_key("salt1", "s1", {"parameterize": k0})
    bases = inputs.bases({"data": later})
    assert bases["data"][:3] == ("parameterize", k0, d0)
    d1 = store.write("gsdf", k1, "s1", {"data": later}, bases)
    with xr.open_dataset(store.path("gsdf", k1) / "data.nc") as own:
        assert set(own.variables) == {"gsdf"}  # not the mesh again
    back = store.read("gsdf", k1, "data", d1)
    xr.testing.assert_identical(back, later)
    assert "factor" not in back
    assert store.bases("gsdf", k1) == [("parameterize", k0)]
    # the base changes: the part that extends it is no longer valid, and is not read
    changed = bytearray((store.path("parameterize", k0) / "part.json").read_bytes())
    (store.path("parameterize", k0) / "part.json").write_bytes(changed.replace(b'"s1"', b'"s9"'))
    assert not store.valid("gsdf", k1)
    with pytest.raises(CorruptPartError, match="missing or changed"):
        store.read("gsdf", k1, "data")


def test_large_float_arrays_are_stored_rounded_to_float32_precision(tmp_path):
    """The store rounds float64 arrays of ROUNDED_SIZE values or more to ROUNDED_BITS
    significant bits: each value within half a unit of the 23rd bit (a relative error of at
    most 2**-24), in about half the bytes for an aorta-sized point array; float32 values and
    values read back are stored unchanged (rounding is idempotent); smaller arrays and integers
    are stored exactly; and the attribute netCDF adds to say so is not in what a reader gets."""
    rng = np.random.default_rng(5)
    points = rng.normal(100.0, 30.0, (40_000, 3))  # an aorta's points, mm
    small = rng.normal(size=(ROUNDED_SIZE - 1,))
    ds = xr.Dataset(
        {
            "points": (("point", "xyz"), points, {"units": "mm"}),
            "small": ("k", small),
            "label": ("point", rng.integers(0, 4, 40_000).astype("i1")),
        }
    )
    store = PartStore(tmp_path)
    k0, k1, k2 = (sample_key(f"salt{i}", "s1", {}) for i in range(3))
    store.write("cohort", k0, "s1", {"data": ds})
    back = store.read("cohort", k0, "data")
    err = np.abs(back["points"].values - points) / np.abs(points)
    assert 0 < err.max() <= 2.0**-24
    np.testing.assert_array_equal(back["small"].values, small)
    np.testing.assert_array_equal(back["label"].values, ds["label"].values)
    assert back["points"].attrs == {"units": "mm"} and ROUNDED_ATTR not in back["points"].attrs
    with xr.open_dataset(store.path("cohort", k0) / "data.nc") as raw:
        assert ROUNDED_ATTR in raw["points"].attrs  # the file says what it holds
    store.write("cohort", k1, "s1", {"data": back})
    np.testing.assert_array_equal(
        store.read("cohort", k1, "data")["points"].values, back["points"].values
    )
    as_f32 = ds.assign(points=ds["points"].astype(np.float32).astype(np.float64))
    store.write("cohort", k2, "s1", {"data": as_f32})
    np.testing.assert_array_equal(
        store.read("cohort", k2, "data")["points"].values, as_f32["points"].values
    )
    exact = tmp_path / "exact.nc"
    ds.to_netcdf(exact, engine="netcdf4", encoding={"points": {"zlib": True, "complevel": 4}})
    rounded = store.size("cohort", k0)
    assert rounded < 0.6 * exact.stat().st_size, (rounded, exact.stat().st_size)


def test_a_mesh_cut_from_its_input_stores_what_it_adds(tmp_path, monkeypatch):
    """A stage whose mesh keeps part of its input mesh's points and faces, in its own order,
    and adds points and faces of its own (stage 01: the cohort's mesh less its head vessels,
    the holes filled) stores the kept points and faces as indices into its input's and only the
    new ones as coordinates: the part reads back bit for bit, in under half the bytes; a
    mesh that shares no point with its input (a moved copy) is stored whole. The subset is
    computed once per sample: choosing the base computes it, the write takes it."""
    import pyvista as pv

    from ssm_lib.pipeline import parts
    from ssm_lib.pipeline.parts import SampleInputs

    calls = []
    count = parts.mesh_subset_of

    def counted(ds, base):
        calls.append(1)
        return count(ds, base)

    monkeypatch.setattr(parts, "mesh_subset_of", counted)

    rng = np.random.default_rng(2)
    sphere = pv.Sphere(theta_resolution=80, phi_resolution=60).triangulate()
    sphere.clear_data()
    store = PartStore(tmp_path)
    k0 = sample_key("salt0", "s1", {})
    cohort = meshes_to_dataset({"s1": sphere})
    cohort["label"] = ("point", np.zeros(sphere.n_points, "i1"))  # not the cut mesh's
    cohort.attrs["title"] = "cohort"
    d0 = store.write("cohort", k0, "s1", {"data": cohort})
    inputs = SampleInputs(tmp_path, "s1", {"cohort": (k0, d0)})
    base = inputs.load("cohort")
    bp, bf = base["points"].values, base["faces"].values
    # keep the faces below z = 0.3, renumber their points in a shuffled order, and cover the
    # hole with a fan of triangles to one new point at the top
    faces = bf[(bp[bf][:, :, 2] < 0.3).all(axis=1)]
    used = rng.permutation(np.unique(faces))
    index = np.full(len(bp), -1)
    index[used] = np.arange(len(used))
    edge = np.array([[a, b] for f in faces for a, b in zip(f, np.roll(f, -1), strict=True)])
    seen = {tuple(e) for e in edge}
    rim = [e for e in edge if (e[1], e[0]) not in seen]
    points = np.vstack([bp[used], [[0.0, 0.0, 0.6]]])  # above the sphere's pole
    top = len(used)
    new_faces = [[index[b], index[a], top] for a, b in rim]
    mesh = pv.PolyData.from_regular_faces(points, np.vstack([index[faces], new_faces]))
    cut = meshes_to_dataset({"s1": mesh})
    cut["patch"] = ("point", (np.arange(len(points)) == top).astype("i1"))
    cut["point_count"] = cut["point_count"] * 1  # none of the base's variables as they are
    cut = cut.drop_vars("xyz")
    bases = inputs.bases({"data": cut})
    assert bases["data"][:3] == ("cohort", k0, d0)
    k1 = sample_key("salt1", "s1", {"cohort": k0})
    d1 = store.write("parent", k1, "s1", {"data": cut}, bases)
    assert store.record("parent", k1)["bases"]["data"]["subset"] is True
    assert len(calls) == 1  # in bases(), not again in write()
    with xr.open_dataset(store.path("parent", k1) / "data.nc") as own:
        assert "points" not in own and "faces" not in own
        assert own.sizes["own_point"] == 1 and own.sizes["own_face"] == len(rim)
    xr.testing.assert_identical(store.read("parent", k1, "data", d1), cut)
    k2 = sample_key("salt2", "s1", {"cohort": k0})
    whole = store.write("whole", k2, "s1", {"data": cut})
    # under half, even with the kept points shuffled (their indices do not compress); a real
    # parent, in its input's order, is a seventh (about 77 of 552 kB)
    assert store.size("parent", k1) < 0.5 * store.size("whole", k2), whole
    moved = cut.assign(points=(cut["points"] + 1.0).astype(np.float32).astype(float))
    k3 = sample_key("salt3", "s1", {"cohort": k0})
    d3 = store.write("moved", k3, "s1", {"data": moved}, inputs.bases({"data": moved}))
    assert "subset" not in store.record("moved", k3).get("bases", {}).get("data", {})
    xr.testing.assert_identical(store.read("moved", k3, "data", d3), moved)


def test_a_distance_that_is_a_signed_distances_magnitude_is_stored_once(tmp_path):
    """Stage 06's geodesic distance is its signed distance's magnitude (gsdf = membership *
    gdf): the part stores gsdf alone and says so in part.json; read back, gdf is |gsdf| with its
    own attributes, bit for bit what storing it would have given (the store's rounding is the
    same for a value and its negative), and the part is about half the bytes."""
    rng = np.random.default_rng(3)
    gdf = rng.uniform(0.0, 180.0, 30_000)  # mm, one aorta's parent
    membership = np.where(rng.random(30_000) < 0.05, -1, 1).astype("i1")
    ds = xr.Dataset(
        {
            "gdf": ("point", gdf, {"units": "mm", "long_name": "geodesic distance"}),
            "membership": ("point", membership),
            "gsdf": ("point", membership * gdf, {"units": "mm"}),
        }
    )
    store = PartStore(tmp_path)
    k0, k1 = (sample_key(f"salt{i}", "s1", {}) for i in range(2))
    store.write("gsdf", k0, "s1", {"data": ds})
    record = json.loads((store.path("gsdf", k0) / "part.json").read_text())
    assert record["magnitudes"] == {
        "data": {"gdf": {"of": "gsdf", "attrs": {"units": "mm", "long_name": "geodesic distance"}}}
    }
    with xr.open_dataset(store.path("gsdf", k0) / "data.nc") as raw:
        assert "gdf" not in raw.variables
    back = store.read("gsdf", k0, "data")
    whole = ds.copy(deep=True)
    whole["gsdf"].values[:5] = 1.0  # gdf is no longer its magnitude: stored whole
    store.write("gsdf", k1, "s1", {"data": whole})
    alone = store.read("gsdf", k1, "data")
    assert "magnitudes" not in json.loads((store.path("gsdf", k1) / "part.json").read_text())
    np.testing.assert_array_equal(back["gdf"].values, alone["gdf"].values)
    np.testing.assert_array_equal(back["gdf"].values, np.abs(back["gsdf"].values))
    assert back["gdf"].attrs == ds["gdf"].attrs and back["gdf"].dims == ("point",)
    assert store.size("gsdf", k0) < 0.6 * store.size("gsdf", k1)


def test_long_text_is_stored_compressed_and_read_back_as_written(tmp_path):
    """A synthetic aorta's ground truth is a JSON text of tens of kB, which as a netCDF string
    of variable length cannot be compressed: text of PACKED_TEXT characters or more is stored
    as compressed characters and read back the same text (non-ASCII included), in about half
    the bytes; short text (sample ids) stays a plain string."""
    from ssm_lib.pipeline.parts import PACKED_TEXT

    rng = np.random.default_rng(4)
    text = json.dumps({"points": np.round(rng.normal(size=(2000, 3)), 6).tolist(), "name": "Ø"})
    assert len(text) >= PACKED_TEXT
    ds = xr.Dataset(
        {"ground_truth": ("sample", [text])}, coords={"sample": ("sample", ["synth_000"])}
    )
    store = PartStore(tmp_path)
    key = sample_key("salt", "synth_000", {})
    store.write("cohort", key, "synth_000", {"truth": ds})
    back = store.read("cohort", key, "truth")
    assert str(back["ground_truth"].values[0]) == text
    assert str(back["sample"].values[0]) == "synth_000"
    with xr.open_dataset(store.path("cohort", key) / "truth.nc") as raw:
        assert raw["ground_truth"].encoding["dtype"] == np.dtype("S1")
        assert raw["sample"].encoding["dtype"] != np.dtype("S1")
    plain = tmp_path / "plain.nc"
    ds.to_netcdf(plain, engine="netcdf4")
    assert store.size("cohort", key) < 0.6 * plain.stat().st_size


def test_a_small_dataset_is_stored_without_hdf5s_overhead_and_reads_back_the_same(tmp_path):
    """netCDF-4 spends a few kB of HDF5 structure on each variable: a part's small dataset
    (an aorta's ends: names, roles, centres, a path) is kept as CDF5 when that is smaller, and
    reads back identical to what its netCDF-4 file held, text (non-ASCII included), int64 and
    rounded floats; a large one stays netCDF-4 (compressed)."""
    from ssm_lib.pipeline.parts import SMALL_FILE, as_read, netcdf_encoding

    rng = np.random.default_rng(6)
    ends = xr.Dataset(
        {
            "end_name": ("end", ["root", "descending", "BCA", "LCCA", "LSA"]),
            "end_role": ("end", ["inlet", "outlet", "outlet", "outlet", "outlet"]),
            "end_center": (("end", "xyz"), rng.normal(size=(5, 3)), {"units": "mm"}),
            "end_path_count": ("end", np.array([100, 90, 30, 30, 24], dtype=np.int64)),
            "end_path": (("path_point", "xyz"), rng.normal(50, 20, (474, 3)), {"units": "mm"}),
        },
        attrs={"note": "Ø 25 mm"},
    )
    big = xr.Dataset({"points": (("point", "xyz"), rng.normal(100, 30, (40_000, 3)))})
    store = PartStore(tmp_path)
    key = sample_key("salt", "s1", {})
    store.write("cohort", key, "s1", {"ends": ends, "data": big})
    folder = store.path("cohort", key)
    assert (folder / "ends.nc").read_bytes()[:4] == b"CDF\x05"
    assert (folder / "data.nc").read_bytes()[:4] == b"\x89HDF"
    plain = tmp_path / "ends4.nc"
    ends.to_netcdf(plain, engine="netcdf4", encoding=netcdf_encoding(ends))
    assert plain.stat().st_size < SMALL_FILE
    assert (folder / "ends.nc").stat().st_size < 0.7 * plain.stat().st_size
    with xr.open_dataset(plain, engine="netcdf4") as f:
        as_netcdf4 = as_read(f.load())
    back = store.read("cohort", key, "ends")
    assert back.identical(as_netcdf4)
    assert str(back.attrs["note"]) == "Ø 25 mm" and back["end_path_count"].dtype == np.int64
    big_back = store.read("cohort", key, "data")["points"].values
    np.testing.assert_allclose(big_back, big["points"].values, rtol=2.0**-ROUNDED_BITS, atol=0)
