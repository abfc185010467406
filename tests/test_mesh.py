"""Mesh reading and validation: analytic loops, and one clear error per kind of bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import pyvista as pv
from conftest import open_cylinder

from ssm_lib.errors import SampleError
from ssm_lib.geometry.mesh import (
    boundary_loops,
    edge_face_counts,
    faces_array,
    save_mesh,
    validate_surface,
)
from ssm_lib.io.mesh_files import read_mesh, read_sidecar
from ssm_lib.pipeline.steps.ingest import ingest_file


def test_cylinder_boundary_loops_are_its_two_ends(cylinder):
    """An open cylinder of radius 10 mm and length 200 mm has two loops: centres at z=0 and
    z=200 (to 1e-9 mm), radius 10 (the vertices lie on the circle), normals pointing out (-z, +z),
    each loop ordered so consecutive vertices are neighbours (edge = 2 R sin(pi/96))."""
    surf = validate_surface(cylinder, "cyl")
    loops = sorted(boundary_loops(surf), key=lambda lp: lp.center[2])
    assert len(loops) == 2
    for lp, z, nz in zip(loops, (0.0, 200.0), (-1.0, 1.0)):
        assert np.allclose(lp.center, [0, 0, z], atol=1e-9)
        assert lp.radius == pytest.approx(10.0, abs=1e-9)
        assert lp.normal[2] == pytest.approx(nz, abs=1e-9)
        pts = surf.points[lp.point_ids]
        steps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
        assert np.allclose(steps, 2 * 10.0 * np.sin(np.pi / 96), rtol=1e-9)


def test_validation_keeps_a_good_mesh_and_merges_duplicate_points(cylinder):
    """An STL-like copy with every triangle's corners duplicated comes back with the cylinder's
    96 x 200 points and no non-manifold edge."""
    tri = faces_array(cylinder)
    soup = pv.PolyData(
        cylinder.points[tri.ravel()],
        np.c_[np.full(len(tri), 3), np.arange(3 * len(tri)).reshape(-1, 3)].ravel(),
    )
    surf = validate_surface(soup, "soup")
    assert surf.n_points == 96 * 200
    assert edge_face_counts(faces_array(surf))[1].max() == 2


# ---- bad inputs: each gives its own clear error naming the sample and the stage


def _error(call, *args, **kwargs) -> str:
    with pytest.raises(SampleError) as info:
        call(*args, **kwargs)
    msg = str(info.value)
    assert not msg.startswith("[") and ": " in msg, msg  # the sample, not the stage
    return msg


def test_bad_unsupported_file_type(tmp_path):
    p = tmp_path / "aorta.txt"
    p.write_text("not a mesh")
    msg = _error(read_mesh, p)
    assert "aorta" in msg and "unsupported file type '.txt'" in msg


def test_bad_corrupt_file(tmp_path):
    p = tmp_path / "broken.vtp"
    p.write_bytes(b"<?xml version='1.0'?><VTKFile type='PolyData'>\x00\x01garbage")
    msg = _error(read_mesh, p)
    assert "broken" in msg and "could not be read" in msg


def test_bad_volume_mesh_is_not_a_surface(tmp_path):
    grid = pv.ImageData(dimensions=(5, 5, 5)).cast_to_unstructured_grid().triangulate()
    msg = _error(validate_surface, grid, "tets")
    assert "tets" in msg and "not a surface" in msg


def test_bad_lines_only_has_no_triangles(tmp_path):
    lines = pv.lines_from_points(np.random.default_rng(0).random((50, 3)) * 100)
    p = tmp_path / "centerline.vtp"
    lines.save(p)
    msg = _error(validate_surface, read_mesh(p), "centerline")
    assert "no surface cells" in msg and "50 lines" not in msg  # 49 segments in one polyline


def test_bad_nan_coordinates():
    m = open_cylinder()
    pts = m.points.copy()
    pts[[5, 17]] = np.nan
    m.points = pts
    msg = _error(validate_surface, m, "nans")
    assert "2 points have NaN or infinite coordinates" in msg


def test_bad_non_manifold_edge():
    """A fin: one extra triangle on an edge of the cylinder makes that edge shared by three."""
    m = open_cylinder()
    tri = faces_array(m)
    a, b = tri[1000, 0], tri[1000, 1]
    pts = np.vstack([m.points, m.points[a] * 1.5])
    faces = np.vstack([tri, [[a, b, len(pts) - 1]]])
    fin = pv.PolyData(pts, np.c_[np.full(len(faces), 3), faces].ravel())
    msg = _error(validate_surface, fin, "fin")
    assert "1 non-manifold edges" in msg


def test_bad_several_components_or_keep_largest():
    two = open_cylinder() + open_cylinder(radius=3, length=50, n_theta=24, n_z=20).translate(
        (100, 0, 0)
    )
    msg = _error(validate_surface, two, "two")
    assert "2 separate components" in msg and "keep_largest" in msg
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kept = validate_surface(two, "two", keep_largest=True)
    assert kept.n_points == 96 * 200
    assert any("kept the largest of 2 components" in str(w.message) for w in caught)


@pytest.mark.parametrize("scale,unit", [(0.001, "metres"), (0.1, "centimetres")])
def test_bad_units_refused_unless_given(scale, unit):
    """A 200 mm aorta written in m (0.2 across) or cm (20 across) is refused with the unit named;
    units= rescales it to the same size in mm."""
    m = open_cylinder().scale(scale)
    msg = _error(validate_surface, m, "small")
    assert f"says {unit}" in msg
    fixed = validate_surface(m, "small", units="m" if unit == "metres" else "cm")
    assert np.allclose(fixed.bounds, open_cylinder().bounds, atol=1e-9)


def test_bad_too_few_vertices():
    m = open_cylinder(n_theta=12, n_z=40)
    msg = _error(validate_surface, m, "coarse")
    assert "only 480 vertices" in msg


def test_bad_sidecar_is_reported(tmp_path):
    p = tmp_path / "a.vtp"
    open_cylinder().save(p)
    (tmp_path / "a.json").write_text("{not json")
    msg = _error(read_sidecar, p)
    assert "a.json is not valid JSON" in msg


@pytest.mark.slow
def test_bad_tube_without_branches(tmp_path):
    """A plain tube is not an aorta with head vessels: ingest refuses it, naming the sample."""
    p = tmp_path / "tube.vtp"
    open_cylinder(radius=12, length=250).save(p)
    msg = _error(ingest_file, p)
    assert "tube" in msg and "no arch branches" in msg


def test_vtk_xml_files_are_written_raw_and_compressed_and_read_back_whole(cylinder, tmp_path):
    """save_mesh's VTP and VTU (raw appended binary, zlib) read back bit for bit, points, cells
    and fields, in under 0.8 of pyvista's base64 file of the same mesh; float32=True stores the
    points and float fields as float32 and leaves integer fields alone; compressor="lzma" says
    so in the file's header and reads back bit for bit too."""
    surf = cylinder.copy()
    rng = np.random.default_rng(0)
    surf.points = surf.points + rng.normal(scale=1e-3, size=surf.points.shape)  # not compressible
    surf.point_data["gsdf"] = rng.normal(size=surf.n_points)
    surf.cell_data["CellEntityIds"] = np.arange(surf.n_cells, dtype=np.int32) % 5
    grid = surf.cast_to_unstructured_grid()
    for mesh, suffix in ((surf, ".vtp"), (grid, ".vtu")):
        ours = save_mesh(mesh, tmp_path / f"ours{suffix}")
        theirs = tmp_path / f"pyvista{suffix}"
        mesh.save(theirs)
        back = pv.read(ours)
        assert np.array_equal(back.points, mesh.points)
        if suffix == ".vtp":
            assert np.array_equal(back.faces, mesh.faces)
        else:
            assert np.array_equal(back.cell_connectivity, mesh.cell_connectivity)
        for key in ("gsdf",):
            assert np.array_equal(back.point_data[key], mesh.point_data[key])
        assert np.array_equal(back.cell_data["CellEntityIds"], mesh.cell_data["CellEntityIds"])
        assert ours.stat().st_size < 0.8 * theirs.stat().st_size
        small = pv.read(save_mesh(mesh, tmp_path / f"f32{suffix}", float32=True))
        assert small.points.dtype == np.float32 and small.point_data["gsdf"].dtype == np.float32
        assert small.cell_data["CellEntityIds"].dtype == np.int32
        np.testing.assert_allclose(small.points, mesh.points, rtol=2**-23)
        packed = save_mesh(mesh, tmp_path / f"lzma{suffix}", compressor="lzma")
        assert b'compressor="vtkLZMADataCompressor"' in packed.read_bytes()[:400]
        again = pv.read(packed)
        assert np.array_equal(again.points, mesh.points)
        assert np.array_equal(again.cell_data["CellEntityIds"], mesh.cell_data["CellEntityIds"])
    with pytest.raises(ValueError, match="compressor='bz2'"):
        save_mesh(surf, tmp_path / "x.vtp", compressor="bz2")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_mesh(surf, tmp_path / "no" / "such" / "folder.vtp")
