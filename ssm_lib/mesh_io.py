"""Reading and writing surface mesh files (VTP, VTK, STL, PLY, OBJ) and their per-sample sidecars."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from ssm_lib.errors import SampleError

MESH_SUFFIXES = (".vtp", ".vtk", ".stl", ".ply", ".obj")
STAGE = "cohort"


def sample_id(path) -> str:
    """Sample ids are the mesh file stems (``saitta_0001``)."""
    return Path(path).stem


def read_mesh(path):
    """Read one mesh file through pyvista; a clear error names the file when it cannot be read."""
    import pyvista as pv

    path = Path(path)
    sid = sample_id(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise SampleError(sid, STAGE, f"{path.name}: unsupported file type {path.suffix!r}",
                          f"give one of {', '.join(MESH_SUFFIXES)}")
    if not path.is_file():
        raise SampleError(sid, STAGE, f"{path} does not exist")
    hint = "check that the file is a complete, uncorrupted mesh"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            mesh = pv.read(path)
        except Exception as exc:  # vtk readers raise many kinds; the user needs file and reason
            raise SampleError(sid, STAGE, f"{path.name} could not be read ({exc})", hint) from exc
    # VTK's readers report a corrupt file through a warning and return an empty mesh.
    errors = [str(w.message) for w in caught if "error" in str(w.message).lower()]
    if errors or mesh.n_points == 0:
        why = errors[0].splitlines()[-1].strip().strip('"') if errors else "no points in it"
        raise SampleError(sid, STAGE, f"{path.name} could not be read ({why})", hint)
    return mesh


def read_sidecar(path) -> dict:
    """The per-sample override beside a mesh (``<stem>.json`` or ``<stem>.yaml``), or ``{}``.

    Keys (all optional): ``inlet``, ``outlet`` ([x, y, z] near that vessel end, mm), ``branches``
    ({name: [x, y, z]} near each branch end), ``superior`` ([x, y, z] direction), ``units``,
    ``distal_cut_mm`` (crop length along the centerline from the root), ``keep_largest``.
    """
    path = Path(path)
    for suffix in (".json", ".yaml", ".yml"):
        side = path.with_suffix(suffix)
        if side.is_file():
            text = side.read_text()
            try:
                if suffix == ".json":
                    return json.loads(text)
                import yaml

                return yaml.safe_load(text) or {}
            except Exception as exc:
                raise SampleError(sample_id(path), STAGE, f"the override {side.name} is not valid "
                                  f"{suffix[1:].upper()} ({exc})", "fix or remove it") from exc
    return {}


def list_meshes(folder) -> list[Path]:
    """Mesh files in a folder, sorted by name; an error if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"cohort folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"no meshes ({', '.join(MESH_SUFFIXES)}) in {folder}")
    return files


def write_mesh(mesh, path) -> Path:
    """Write a mesh (format from the suffix, VTP recommended: it keeps every field)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.save(path)
    return path
