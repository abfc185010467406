"""Segmentations as input (ssm_lib.io.label_maps, ssm_lib.geometry.segmentation): a voxelised
sphere in closed form, written in the three formats; the label picked and bad label maps
refused, each with its reason; then every label map of ../shared/data/real against the surface
its authors made from it."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.errors import SampleError
from ssm_lib.io.label_maps import read_label_map, read_segmentation

CENTRE_LPS = np.array([10.0, -20.0, 30.0])
RADIUS = 12.0


def _sphere_image(values=(1,), spacing=(0.8, 0.8, 2.0), angle=30.0):
    """A label image (SimpleITK) of a sphere of radius 12 mm at LPS (10, -20, 30), on voxels of
    0.8 x 0.8 x 2 mm turned 30 degrees about z; with two values, the sphere's +x half takes the
    second."""
    import SimpleITK as sitk

    c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    direction = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    spacing = np.asarray(spacing, dtype=float)
    shape = np.array([45, 45, 20])
    origin = CENTRE_LPS - direction @ (spacing * (shape - 1) / 2)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    world = origin + (ijk * spacing) @ direction.T
    inside = np.linalg.norm(world - CENTRE_LPS, axis=-1) < RADIUS
    data = np.where(inside, values[0], 0).astype(np.uint8)
    if len(values) > 1:
        data[inside & (world[..., 0] > CENTRE_LPS[0])] = values[1]
    image = sitk.GetImageFromArray(np.transpose(data, (2, 1, 0)).copy())
    image.SetSpacing(tuple(spacing))
    image.SetOrigin(tuple(origin))
    image.SetDirection(tuple(direction.ravel()))
    return image


@pytest.mark.parametrize("suffix", [".nrrd", ".nii.gz", ".mha"])
def test_a_voxelised_sphere_comes_back_round_and_in_ras(tmp_path, suffix):
    """A sphere of radius 12 mm on anisotropic, rotated voxels, written as NRRD, NIfTI and
    MetaImage: its surface is closed, lies within 0.15 mm of the sphere on average (the
    voxels' staircase, 0.8 mm in plane and 2 mm across slices, smoothed away) and no point
    is 0.6 mm off; its centre is the sphere's in RAS, (-10, 20, 30), to 0.05 mm: LPS is turned
    to RAS, and the voxels' direction is applied the right way round (transposed, the centre
    would move by 25 mm); its volume is the sphere's to 2 % (measured: 0.10 mm, 0.49 mm, 1e-4 mm,
    1.4 % smaller: the blur rounds a convex shape inward)."""
    import SimpleITK as sitk

    from ssm_lib.geometry.mesh import edge_face_counts, faces_array

    path = tmp_path / f"sphere{suffix}"
    sitk.WriteImage(_sphere_image(), str(path))
    surf = read_segmentation(path)
    _, counts = edge_face_counts(faces_array(surf))
    assert (counts == 2).all()
    lps = np.asarray(surf.points) * [-1, -1, 1]
    off = np.abs(np.linalg.norm(lps - CENTRE_LPS, axis=1) - RADIUS)
    assert off.mean() < 0.15 and off.max() < 0.6, (off.mean(), off.max())
    centre_ras = CENTRE_LPS * [-1, -1, 1]
    assert np.allclose(np.asarray(surf.points).mean(axis=0), centre_ras, atol=0.05)
    assert abs(surf.volume / (4 / 3 * np.pi * RADIUS**3) - 1) < 0.02


def test_the_label_is_picked_and_bad_label_maps_are_refused(tmp_path):
    """Two labels (1 and 2, each half the sphere): without ``label`` the map is refused with its
    values named; ``label=2`` takes half the sphere, ``[1, 2]`` all of it; an unknown value, an
    empty map, voxels 10 times longer one way than another and an NRRD without its 'space'
    (the orientation unknown) are each refused with the reason."""
    import SimpleITK as sitk

    two = tmp_path / "two.nrrd"
    sitk.WriteImage(_sphere_image(values=(1, 2)), str(two))
    with pytest.raises(SampleError, match="holds labels 1, 2"):
        read_label_map(two)
    half, _ = read_label_map(two, 2)
    whole, _ = read_label_map(two, [1, 2])
    assert 0.4 < half.sum() / whole.sum() < 0.6
    with pytest.raises(SampleError, match=r"no label 3 \(its labels: 1, 2\)"):
        read_label_map(two, 3)
    empty = tmp_path / "empty.nrrd"
    sitk.WriteImage(_sphere_image(values=(0,)), str(empty))
    with pytest.raises(SampleError, match="has no voxels"):
        read_label_map(empty)
    flat = tmp_path / "flat.nii.gz"
    sitk.WriteImage(_sphere_image(spacing=(0.4, 0.4, 4.0)), str(flat))
    with pytest.raises(SampleError, match="10.0 times longer"):
        read_label_map(flat)
    bare = tmp_path / "bare.nrrd"  # a raw NRRD with no space field
    data = np.zeros((4, 4, 4), np.uint8)
    data[1:3, 1:3, 1:3] = 1
    header = b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\n"
    bare.write_bytes(header + data.tobytes())
    with pytest.raises(SampleError, match="no 'space' field"):
        read_label_map(bare)


def _pairs(real_data):
    """(label map, the shared surface made from it) for every label map of the real data."""
    out = []
    for lab in sorted((real_data / "avt_dongyang" / "labels").glob("D*.seg.nrrd")):
        out.append((lab, real_data / "avt_dongyang" / f"avt_{lab.name.split('.')[0]}.vtp"))
    for lab in sorted((real_data / "saitta_vmp" / "labels").glob("aorta_*.nii.gz")):
        number = lab.name.split("_")[1].split(".")[0]
        out.append((lab, real_data / "saitta_vmp" / f"saitta_{number}.vtp"))
    return out


def _avt_surface_exact(points, label_path, iso=0.8, pad=2):
    """The shared AVT surface's points put where its own script meant them.

    ``avt2surf.py`` (beside the AVT meshes) resamples the padded mask by ``scipy.ndimage.zoom``
    with the factors spacing / 0.8 and maps the contour back by dividing by them; zoom's grid
    holds round(n x factor) samples spanning the same extent, so the exact map is
    (n - 1) / (n_out - 1), and the shared surfaces are stretched along z by up to 2 mm at the
    ends of the volume (D1: its top 1.8 mm above the mask's top face). Undone here from the
    label map's header, as the script computes it."""
    import SimpleITK as sitk

    reader = sitk.ImageFileReader()
    reader.SetFileName(str(label_path))
    reader.ReadImageInformation()
    spacing = np.array(reader.GetSpacing())
    axes = (np.array(reader.GetDirection()).reshape(3, 3) * spacing).T  # rows: axis vectors
    origin = np.array(reader.GetOrigin())
    n_pad = np.array(reader.GetSize()) + 2 * pad
    zoom = spacing / iso
    n_out = np.round(n_pad * zoom)
    index = (np.asarray(points) * [-1, -1, 1] - origin) @ np.linalg.inv(axes)
    exact = (index + pad) * zoom * (n_pad - 1) / (n_out - 1) - pad
    return (origin + exact @ axes) * [-1, -1, 1]


@pytest.mark.real
@pytest.mark.slow
def test_every_real_label_map_gives_the_surface_made_from_it(real_data):
    """Each of the 20 label maps (12 AVT .seg.nrrd at 0.7 x 0.7 x 3 mm, LPS; 8 saitta .nii.gz,
    RAS) gives a closed surface within 0.5 mm of the shared VTP made from it, on average both
    ways (the AVT ones with their script's stretch undone, see above), and within 2 % of its
    volume."""
    import pyvista as pv

    from ssm_lib.geometry.mesh import edge_face_counts, faces_array

    pairs = _pairs(real_data)
    assert len(pairs) == 20
    rows = []
    for lab, vtp in pairs:
        surf = read_segmentation(lab)
        ref = pv.read(vtp)
        if lab.name.endswith(".seg.nrrd"):
            ref.points = _avt_surface_exact(ref.points, lab)
        _, counts = edge_face_counts(faces_array(surf))
        assert (counts == 2).all(), lab.name
        there = np.abs(surf.compute_implicit_distance(ref)["implicit_distance"]).mean()
        back = np.abs(ref.compute_implicit_distance(surf)["implicit_distance"]).mean()
        rows.append((lab.name, there, back, surf.volume / ref.volume))
    print("\n".join(f"{n}: {a:.3f} / {b:.3f} mm, volume x {v:.4f}" for n, a, b, v in rows))
    for name, there, back, vol in rows:
        assert there < 0.5 and back < 0.5, (name, there, back)
        assert abs(vol - 1) < 0.02, (name, vol)


@pytest.mark.real
@pytest.mark.slow
def test_a_label_map_runs_through_ingest_as_its_surface_does(real_data, tmp_path):
    """saitta 0002 (NIfTI) and AVT D6 (.seg.nrrd) ingested from their label maps find what their
    shared VTPs find: the same ends (inlet, outlet, the same count), the same arch vessels, and
    their inlet within 3 mm."""
    from ssm_lib.pipeline.steps.ingest import ingest_file

    for lab, vtp in [
        (real_data / "saitta_vmp" / "labels" / "aorta_0002.nii.gz", "saitta_0002.vtp"),
        (real_data / "avt_dongyang" / "labels" / "D6.seg.nrrd", "avt_D6.vtp"),
    ]:
        from_labels = ingest_file(lab)
        from_vtp = ingest_file(lab.parents[1] / vtp)
        assert from_labels.sample == lab.name.split(".")[0]
        a, b = from_labels.aorta, from_vtp.aorta
        assert sorted(e.role for e in a.ends) == sorted(e.role for e in b.ends), lab.name
        # the same vessels; two ostia 1-2 mm apart may be one ("BCA+LCCA") on one surface and
        # two on the other (saitta 0002: one from its label map, two from the VTP, which was
        # smoothed 40 times with a pass band of 0.05 against 20 and 0.1 here)
        vessels = [set("+".join(x.branches).split("+")) for x in (a, b)]
        assert vessels[0] == vessels[1], (lab.name, a.branches, b.branches)
        inlet_a, inlet_b = (next(e.center for e in x.ends if e.role == "inlet") for x in (a, b))
        assert np.linalg.norm(np.asarray(inlet_a) - inlet_b) < 3.0, lab.name
