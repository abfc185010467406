"""Segmentations as input: label maps in NRRD (3D Slicer's ``.seg.nrrd`` too), NIfTI and
MetaImage, read with SimpleITK, their label picked and made into a surface in patient RAS mm.

One reader for the three formats: SimpleITK (ITK) gives every format the same physical space,
LPS mm (the DICOM convention: x to the patient's left, y posterior, z superior), from NRRD's
``space directions``, NIfTI's qform/sform and MetaImage's ``TransformMatrix``. The surface is
then turned to RAS (x and y negated), as 3D Slicer writes models and as the shared meshes are.

Which voxels are the aorta (the sidecar's ``label`` key, or ``label=`` here):

- a value (``2``) or a list of values (``[1, 2]``);
- in a ``.seg.nrrd``, a segment's name (``"aorta"``, case-insensitive);
- nothing: a binary map's non-zero voxels, or the one segment of a ``.seg.nrrd`` named like
  "aorta"; a map with several values and no such name is refused, naming its values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ssm_lib.errors import SampleError

__all__ = ["LABEL_SUFFIXES", "read_label_map", "read_segmentation"]

#: the label-map file types read (``.seg.nrrd`` is a ``.nrrd``; ``.mhd`` comes with its data file)
LABEL_SUFFIXES = (".nrrd", ".nii", ".nii.gz", ".mha", ".mhd")
#: a label map whose largest voxel spacing is more than this many times its smallest is refused
#: (the AVT maps are 0.54-0.75 mm in plane on 2.5-3 mm slices: up to 5.6)
MAX_ANISOTROPY = 8.0
#: LPS to RAS
_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])


def _meta(reader, key: str) -> str | None:
    return reader.GetMetaData(key) if reader.HasMetaDataKey(key) else None


def _segments(reader) -> list[dict]:
    """A ``.seg.nrrd``'s segments: name, label value and layer (3D Slicer's metadata)."""
    out = []
    k = 0
    while reader.HasMetaDataKey(f"Segment{k}_ID"):
        out.append(
            {
                "name": _meta(reader, f"Segment{k}_Name") or _meta(reader, f"Segment{k}_ID"),
                "value": int(_meta(reader, f"Segment{k}_LabelValue") or 1),
                "layer": int(_meta(reader, f"Segment{k}_Layer") or 0),
            }
        )
        k += 1
    return out


def _orientation_problem(reader, name: str) -> str | None:
    """Why the file's voxel-to-patient orientation is unknown, or None."""
    io = _meta(reader, "ITK_InputFilterName") or ""
    if io.startswith("Nrrd") and _meta(reader, "NRRD_space") is None:
        return f"{name} has no 'space' field: its orientation in the patient is unknown"
    if io.startswith("Nifti"):
        codes = [_meta(reader, "qform_code"), _meta(reader, "sform_code")]
        if all(c in (None, "0") for c in codes):
            return f"{name} has neither a qform nor an sform: its orientation is unknown"
    return None


def read_label_map(path, label=None, *, sample: str = "", max_anisotropy: float = MAX_ANISOTROPY):
    """The aorta's voxels of a label map and their voxel-to-RAS transform.

    Returns
    -------
    mask : bool array (ni, nj, nk)
    index_to_ras : array (4, 4)
        Voxel index (i, j, k, 1) to RAS mm.

    Raises
    ------
    SampleError
        The file cannot be read, its orientation is unknown, its spacing too anisotropic, the
        label unknown or empty.
    """
    import SimpleITK as sitk

    path = Path(path)
    sid = sample or path.name
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        why = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise SampleError(
            sid,
            f"{path.name} could not be read as a label map ({why[:200]})",
            "check that it is a complete NRRD, NIfTI or MetaImage file",
        ) from None
    problem = _orientation_problem(reader, path.name)
    if problem:
        raise SampleError(
            sid, problem, "write it again from the scanner's DICOM, or from 3D Slicer"
        )
    spacing = np.asarray(reader.GetSpacing(), dtype=np.float64)
    if len(spacing) != 3:
        raise SampleError(sid, f"{path.name} is a {len(spacing)}-D image", "give a 3-D label map")
    ratio = float(spacing.max() / spacing.min())
    if ratio > max_anisotropy:
        raise SampleError(
            sid,
            f"{path.name} has voxels of {' x '.join(f'{v:.3g}' for v in spacing)} mm, "
            f"{ratio:.1f} times longer one way than another (at most {max_anisotropy:g})",
            "resample it to thinner slices, or raise the limit (max_anisotropy)",
        )
    image = reader.Execute()
    data = sitk.GetArrayViewFromImage(image)  # (k, j, i) or (k, j, i, layer)
    data = np.asarray(data)
    if data.ndim == 3:
        data = data[..., None]
    data = np.transpose(data, (2, 1, 0, 3))  # (i, j, k, layer)
    segments = _segments(reader)
    mask = _select(data, label, segments, sid, path.name)
    if not mask.any():
        raise SampleError(
            sid, f"{path.name}: label {label!r} has no voxels", "check the label map's label"
        )
    direction = np.asarray(image.GetDirection(), dtype=np.float64).reshape(3, 3)
    origin = np.asarray(image.GetOrigin(), dtype=np.float64)
    a = np.eye(4)
    a[:3, :3] = _LPS_TO_RAS @ direction @ np.diag(spacing)
    a[:3, 3] = _LPS_TO_RAS @ origin
    return mask, a


def _values(data: np.ndarray) -> list[int]:
    """The non-zero values of a label array (by counting, for small unsigned labels)."""
    if data.dtype.kind == "u" and data.itemsize <= 2:
        found = np.flatnonzero(np.bincount(data.ravel())) if data.size else np.zeros(0, int)
        return [int(v) for v in found if v != 0]
    return sorted(int(v) for v in np.unique(data) if v != 0)


def _select(data, label, segments, sid, name) -> np.ndarray:
    """The voxels of ``label`` in a (i, j, k, layer) label array."""
    values = _values(data)
    if isinstance(label, str):
        hit = [s for s in segments if s["name"].lower() == label.lower()]
        if not hit:
            names = ", ".join(repr(s["name"]) for s in segments) or "none"
            raise SampleError(
                sid, f"{name} has no segment named {label!r} (segments: {names})", "pick one"
            )
        s = hit[0]
        return data[..., s["layer"]] == s["value"]
    if label is None:
        named = [s for s in segments if "aorta" in s["name"].lower()]
        if len(named) == 1:
            s = named[0]
            return data[..., named[0]["layer"]] == s["value"]
        if len(values) > 1:
            raise SampleError(
                sid,
                f"{name} holds labels {', '.join(map(str, values))}",
                "name the aorta's value with 'label' in the sample's sidecar (<sample>.json)",
            )
        return (data != 0).any(axis=3)
    wanted = [int(v) for v in np.atleast_1d(label)]
    unknown = [v for v in wanted if v not in values]
    if unknown:
        raise SampleError(
            sid,
            f"{name} has no label {', '.join(map(str, unknown))} "
            f"(its labels: {', '.join(map(str, values)) or 'none'})",
            "give one of its labels",
        )
    return np.isin(data, wanted).any(axis=3)


def read_segmentation(path, options: dict | None = None, *, sample: str = ""):
    """The aorta's surface from a label map, in RAS mm (:func:`ssm_lib.geometry.segmentation.
    mask_surface`). ``options``: ``label`` (see the module), ``max_anisotropy``, and the surface's
    ``iso_mm``, ``sigma_mm``, ``smoothing`` and ``target_faces``."""
    from ssm_lib.geometry.segmentation import mask_surface

    opts = dict(options or {})
    mask, a = read_label_map(
        path,
        opts.get("label"),
        sample=sample,
        max_anisotropy=float(opts.get("max_anisotropy", MAX_ANISOTROPY)),
    )
    return mask_surface(
        mask,
        a,
        iso=opts.get("iso_mm"),
        sigma=opts.get("sigma_mm"),
        smoothing=int(opts.get("smoothing", 20)),
        target_faces=int(opts.get("target_faces", 80_000)),
    )
