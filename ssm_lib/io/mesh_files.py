"""Reading and writing surface mesh files (VTP, VTK, STL, PLY, OBJ), reading segmentations
(NRRD, NIfTI, MetaImage label maps, made into surfaces by :mod:`ssm_lib.io.label_maps`), and
their per-sample sidecars."""

from __future__ import annotations

import json
import logging
import os
import re
import warnings
from pathlib import Path

from ssm_lib.errors import SampleError
from ssm_lib.io.label_maps import LABEL_SUFFIXES

MESH_SUFFIXES = (".vtp", ".vtk", ".stl", ".ply", ".obj")
#: every input a cohort folder may hold
INPUT_SUFFIXES = MESH_SUFFIXES + LABEL_SUFFIXES
#: what a sample id drops from a file name, longest first
_ID_SUFFIXES = (".seg.nrrd", ".nii.gz")


def input_suffix(path) -> str:
    """A file's input type: its suffix, lower case, ``.nii.gz`` counted as one."""
    name = Path(path).name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def sample_id(path) -> str:
    """Sample ids are the input file names without their type (``saitta_0001`` from
    ``saitta_0001.vtp``, ``D1`` from ``D1.seg.nrrd``, ``aorta_0001`` from ``aorta_0001.nii.gz``)."""
    name = Path(path).name
    for suffix in _ID_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return Path(path).stem


def path_problem(path) -> str | None:
    """Why ``path`` cannot be read as a mesh file, in words a user can act on, or None.

    Cheap checks only (no parsing): a broken symbolic link, a folder, not a regular file, no read
    permission, an empty file.
    """
    path = Path(path)
    if path.is_symlink() and not path.exists():
        return f"{path.name} is a broken symbolic link (to {os.readlink(path)})"
    if not path.exists():
        return f"{path} does not exist"
    if path.is_dir():
        return f"{path.name} is a folder, not a mesh file"
    if not path.is_file():
        return f"{path.name} is not a regular file"
    if not os.access(path, os.R_OK):
        return f"{path.name} cannot be read (permission denied)"
    if path.stat().st_size == 0:
        return f"{path.name} is empty (0 bytes)"
    return None


def _format_problem(path: Path) -> str | None:
    """Whether the first bytes of a file look like its suffix's format (VTK's readers, given
    random bytes, report their internals or return an empty mesh)."""
    suffix = path.suffix.lower()
    with open(path, "rb") as f:
        head = f.read(512)
    size = path.stat().st_size
    text = head.lstrip()
    if suffix == ".vtp":
        if not (text.startswith(b"<?xml") or text.startswith(b"<VTKFile")):
            return f"{path.name} is not a VTP file (no XML VTKFile header)"
    elif suffix == ".vtk":
        if not (
            head.startswith(b"# vtk DataFile")
            or text.startswith(b"<?xml")
            or text.startswith(b"<VTKFile")
        ):
            return f"{path.name} is not a VTK file (no '# vtk DataFile' header)"
    elif suffix == ".ply":
        if not head.startswith(b"ply"):
            return f"{path.name} is not a PLY file (no 'ply' header)"
    elif suffix == ".stl":
        # binary STL: 80-byte header, uint32 triangle count, 50 bytes per triangle
        n = int.from_bytes(head[80:84], "little") if len(head) >= 84 else -1
        binary = n >= 0 and size == 84 + 50 * n
        if not binary and text[:5].lower() != b"solid":
            return (
                f"{path.name} is not an STL file (neither ASCII, starting with 'solid', nor "
                f"binary: {size} bytes do not match its triangle count)"
            )
    return None


def _vtk_reason(text: str) -> str:
    """The last line of a VTK message without VTK's class names and memory addresses."""
    line = text.strip().splitlines()[-1].strip().strip('"') if text.strip() else ""
    line = re.sub(r"\s*\(0x[0-9a-fA-F]+\)", "", line)
    line = re.sub(r"^.*?:\s*(?=[A-Z])", "", line) if ": " in line else line
    return line.rstrip(".")


def _quiet_vtk(record: logging.LogRecord) -> bool:
    """Drop pyvista's copies of VTK reader errors from the log: read_mesh turns them into the
    sample's own error message."""
    return not record.pathname.endswith(os.path.join("utilities", "observers.py"))


def read_mesh(path, options: dict | None = None):
    """Read one mesh file through pyvista, or make the surface of a label map's aorta
    (``options``: the sidecar's label-map keys, see :func:`ssm_lib.io.label_maps.
    read_segmentation`); a clear error names the file when it cannot be read."""
    import pyvista as pv

    path = Path(path)
    sid = sample_id(path)
    if input_suffix(path) not in INPUT_SUFFIXES:
        raise SampleError(
            sid,
            f"{path.name}: unsupported file type {path.suffix!r}",
            f"give one of {', '.join(INPUT_SUFFIXES)}",
        )
    hint = "check that the file is a complete, uncorrupted mesh"
    problem = path_problem(path)
    if problem:
        raise SampleError(sid, problem, "fix or remove it")
    if input_suffix(path) in LABEL_SUFFIXES:
        from ssm_lib.io.label_maps import read_segmentation

        try:
            return read_segmentation(path, options, sample=sid)
        except ValueError as exc:  # the label's mask made no surface
            raise SampleError(sid, f"{path.name}: {exc}", "check the label map's label") from None
    try:
        problem = _format_problem(path)
    except OSError as exc:
        raise SampleError(
            sid, f"{path.name} cannot be read ({exc.strerror})", "fix or remove it"
        ) from exc
    if problem:
        raise SampleError(sid, problem, hint)
    root_log = logging.getLogger()
    root_log.addFilter(_quiet_vtk)
    try:
        with (
            warnings.catch_warnings(record=True) as caught,
            pv.VtkErrorCatcher(send_to_logging=False) as vtk_errors,
        ):
            warnings.simplefilter("always")
            try:
                mesh = pv.read(path)
            except Exception as exc:  # vtk readers raise many kinds; the user needs the reason
                raise SampleError(
                    sid, f"{path.name} could not be read ({_vtk_reason(str(exc))})", hint
                ) from exc
    finally:
        root_log.removeFilter(_quiet_vtk)
    # VTK's readers report a corrupt file through an error event or a warning and return an
    # empty mesh.
    errors = [e.alert for e in vtk_errors.error_events]
    errors += [str(w.message) for w in caught if "error" in str(w.message).lower()]
    if errors or mesh.n_points == 0:
        why = _vtk_reason(errors[0]) if errors else "no points in it"
        raise SampleError(sid, f"{path.name} could not be read ({why})", hint)
    return mesh


def read_sidecar(path) -> dict:
    """The per-sample override beside a mesh (``<stem>.json`` or ``<stem>.yaml``), or ``{}``.

    Keys (all optional): ``inlet``, ``outlet`` ([x, y, z] near that vessel end, mm), ``branches``
    ({name: [x, y, z]} near each branch end), ``superior`` ([x, y, z] direction), ``units``,
    ``distal_cut_mm`` (crop length along the centerline from the root), ``keep_largest``.
    """
    path = Path(path)
    for suffix in (".json", ".yaml", ".yml"):
        side = path.parent / f"{sample_id(path)}{suffix}"
        if side.is_file():
            try:
                text = side.read_text()
            except (OSError, UnicodeDecodeError) as exc:
                raise SampleError(
                    sample_id(path),
                    f"the override {side.name} cannot be read ({exc})",
                    "fix or remove it",
                ) from exc
            try:
                if suffix == ".json":
                    return json.loads(text)
                import yaml

                return yaml.safe_load(text) or {}
            except Exception as exc:
                raise SampleError(
                    sample_id(path),
                    f"the override {side.name} is not valid {suffix[1:].upper()} ({exc})",
                    "fix or remove it",
                ) from exc
    return {}


def cohort_folders(folder) -> list[Path]:
    """The folders a cohort folder's samples are read from: the folder itself when it holds
    meshes or label maps, else its immediate subfolders that do (a collection of datasets,
    such as ``../shared/data/real`` with its ``avt_dongyang`` and ``saitta_vmp``; a dataset's
    own subfolders, such as its ``labels``, are one level further down and not read)."""
    folder = Path(folder)

    def has_inputs(d: Path) -> bool:
        return any(input_suffix(p) in INPUT_SUFFIXES for p in d.iterdir())

    if has_inputs(folder):
        return [folder]
    return sorted(d for d in folder.iterdir() if d.is_dir() and has_inputs(d))


def list_meshes(folder) -> list[Path]:
    """Everything in a cohort folder with a mesh suffix, sorted by name (or in its immediate
    subfolders, when it has none itself: :func:`cohort_folders`); an error if there is none.
    Broken links and folders named like meshes are listed too, so that each becomes one
    refused sample with its reason (:func:`read_mesh`) instead of stopping the cohort."""
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(
            f"cohort folder {folder} does not exist; give an existing folder "
            "of meshes (--cohort DIR or cohort.source)"
        )
    if not folder.is_dir():
        raise NotADirectoryError(
            f"cohort folder {folder} is a file, not a folder; give the "
            "folder that holds the meshes (--cohort DIR or cohort.source)"
        )
    try:
        files = sorted(
            (
                p
                for d in cohort_folders(folder)
                for p in d.iterdir()
                if input_suffix(p) in INPUT_SUFFIXES
            ),
            key=lambda p: p.name,
        )
    except PermissionError:
        raise PermissionError(
            f"cohort folder {folder} cannot be listed (permission denied)"
        ) from None
    if not files:
        raise FileNotFoundError(
            f"no meshes or label maps ({', '.join(INPUT_SUFFIXES)}) in cohort folder {folder} "
            "or its immediate subfolders"
        )
    return files


def samples_by_id(paths) -> tuple[dict[str, Path], dict[str, SampleError]]:
    """Sample id -> mesh path, and the refused ids: two files with one stem (``a.vtp`` and
    ``a.stl``) would be one sample, so neither is taken and both are named in the error."""
    groups: dict[str, list[Path]] = {}
    for p in map(Path, paths):
        groups.setdefault(sample_id(p), []).append(p)
    ok, refused = {}, {}
    for sid, group in groups.items():
        if len(group) == 1:
            ok[sid] = group[0]
        else:
            names = ", ".join(
                str(p) if len({q.name for q in group}) < len(group) else p.name for p in group
            )
            refused[sid] = SampleError(sid, f"two files for sample {sid}: {names}", "keep one")
    return ok, refused


def write_mesh(mesh, path) -> Path:
    """Write a mesh (format from the suffix, VTP recommended: it keeps every field;
    :func:`ssm_lib.geometry.mesh.save_mesh`)."""
    from ssm_lib.geometry.mesh import save_mesh

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_mesh(mesh, path)
