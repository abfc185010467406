"""One CFD case folder from one whole-aorta surface: capped and labelled, volume-meshed, with its
boundary conditions, checked, and written whole or not at all.

A case folder holds:

- ``surface.vtp``: the capped surface, cell array ``CellEntityIds`` (wall 1, inlet 2, outlets 3+);
- one STL per face (``wall.stl``, ``root.stl``, ``descending.stl``, ``BCA.stl``, ...), which is
  how SimVascular and OpenFOAM users import surfaces;
- ``mesh.vtu``: the tetrahedra and the boundary-layer prisms (``CellEntityIds`` 0) and the
  labelled boundary (triangles, and quadrilaterals where the layers meet the caps);
- ``case.json``: the faces (names, ids, areas, equivalent radii), the boundary conditions
  (:mod:`ssm_lib.cfd.boundary`), the mesh's quality (:func:`ssm_lib.cfd.volume.tet_quality`), the
  checks passed, the times, and whatever the caller records (mode weights, seed).

The folder is built under a temporary name beside its final one and renamed when every file is
written and every check of :mod:`ssm_lib.cfd.checks` has passed: a refused or interrupted case
leaves nothing behind under its name.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ssm_lib.cfd.boundary import boundary_conditions
from ssm_lib.cfd.caps import cap_whole_surface
from ssm_lib.cfd.checks import (
    enclosed_volume,
    flow_problems,
    surface_problems,
    volume_problems,
    volume_tolerance,
)
from ssm_lib.cfd.volume import prism_volumes, tet_quality, tetrahedralize
from ssm_lib.errors import SampleError
from ssm_lib.geometry.mesh import save_mesh

__all__ = ["CaseRefused", "make_case"]


class CaseRefused(SampleError):
    """A case that fails a check: ``CaseRefused(name, "what: why")``."""


def _write_stl(points: np.ndarray, tris: np.ndarray, path: Path) -> None:
    import pyvista as pv

    used, inverse = np.unique(tris, return_inverse=True)
    pv.PolyData.from_regular_faces(points[used], inverse.reshape(-1, 3)).save(path, binary=True)


def make_case(
    whole,
    vessel_names: Sequence[str],
    root_point: np.ndarray,
    folder: str | Path,
    *,
    edge_size: float = 1.0,
    extension: float = 0.0,
    layers: int = 3,
    first_layer: float | None = None,
    growth: float = 1.2,
    bc: dict | None = None,
    record: dict | None = None,
    threads: int = 1,
    times: dict | None = None,
) -> dict:
    """Make the case folder ``folder`` from a whole-aorta surface.

    Parameters
    ----------
    whole : pyvista.PolyData
        A whole-aorta surface with open flat ends and a cell ``label`` (0 parent, j vessel j).
    vessel_names, root_point, extension
        See :func:`ssm_lib.cfd.caps.cap_whole_surface`.
    folder : path
        The case folder to make; it must not exist.
    edge_size : float
        Target edge size of the volume mesh (mm).
    layers, first_layer, growth
        Boundary-layer prisms along the wall: see :func:`ssm_lib.cfd.volume.tetrahedralize`.
    bc : dict, optional
        Keyword arguments of :func:`ssm_lib.cfd.boundary.boundary_conditions`.
    record : dict, optional
        Extra entries of ``case.json`` (e.g. the mode weights and the seed).
    times : dict, optional
        Times (s) of earlier steps to record beside this function's (e.g. the whole surface's).

    Returns
    -------
    dict
        The content of ``case.json``.

    Raises
    ------
    CaseRefused
        A check failed; nothing is left under ``folder``.
    """
    folder = Path(folder)
    name = folder.name
    if folder.exists():
        raise FileExistsError(f"{folder} exists; cases are never overwritten")
    times = dict(times or {})
    t0 = time.perf_counter()
    try:
        capped = cap_whole_surface(whole, vessel_names, root_point, extension=extension)
    except ValueError as exc:
        raise CaseRefused(name, f"caps: {exc}") from None
    surf = capped.mesh
    pts = np.asarray(surf.points)
    tris = np.asarray(surf.regular_faces)
    ids = np.asarray(surf.cell_data["CellEntityIds"])
    expected = [f.id for f in capped.faces]
    problems = surface_problems(pts, tris, ids, expected)
    if problems:
        raise CaseRefused(name, "surface: " + "; ".join(problems))
    times["surface_s"] = time.perf_counter() - t0

    outlets = [f.as_dict() for f in capped.faces if f.kind == "outlet"]
    conditions = boundary_conditions(outlets, **(bc or {}))
    problems = flow_problems(conditions)
    if problems:
        raise CaseRefused(name, "boundary conditions: " + "; ".join(problems))

    t1 = time.perf_counter()
    try:
        vm = tetrahedralize(
            pts,
            tris,
            ids,
            edge_size,
            layers=layers,
            first_layer=first_layer,
            growth=growth,
            threads=threads,
            min_radius=min(f.radius for f in capped.caps),
        )
    except ValueError as exc:
        raise CaseRefused(name, f"volume mesh: {exc}") from None
    times["volume_mesh_s"] = time.perf_counter() - t1
    volume = enclosed_volume(pts, tris)
    inlet = next(f for f in capped.faces if f.kind == "inlet")
    planes = {f.id: (f.center, f.normal) for f in capped.caps}
    tolerance = volume_tolerance(vm.edge_size, inlet.radius)
    problems = volume_problems(vm, expected, volume, tolerance, planes)
    if problems:
        raise CaseRefused(name, "volume mesh: " + "; ".join(problems))
    quality = tet_quality(vm.points, vm.tets)  # the dihedral angles and ratios: tetrahedra
    prism_volume = prism_volumes(vm.points, vm.prisms)[1] if len(vm.prisms) else np.zeros(0)
    quality["volume_mm3"] += float(prism_volume.sum())  # the whole mesh's
    quality |= {
        "edge_size_mm": float(edge_size),
        "edge_size_used_mm": float(vm.edge_size),
        "prisms": int(len(vm.prisms)),
        "boundary_layers": len(vm.layers),
        "boundary_layer_heights_mm": [round(h, 4) for h in vm.layers],
        "min_prism_volume_mm3": float(prism_volume.min()) if len(prism_volume) else None,
        "boundary_triangles": int(len(vm.boundary)),
        "boundary_quadrilaterals": int(len(vm.quads)),
        "points": int(len(vm.points)),
        "surface_volume_mm3": volume,
        "mesher": vm.mesher,
        "boundary_layers_asked": int(layers),
        "mesher_attempts_failed": list(vm.notes),
        # the wall was meshed with its creases rounded: it then differs from surface.vtp there
        "wall_rounded_points": vm.wall_rounded[0],
        "wall_rounded_max_mm": round(vm.wall_rounded[1], 4),
    }
    case = {
        "name": name,
        "faces": [f.as_dict() for f in capped.faces],
        "cell_entity_ids": {f.name: f.id for f in capped.faces},
        "flow_extension_radii": float(extension),
        "boundary_conditions": conditions,
        "mesh": quality,
        "checks": [
            "surface: closed, manifold, one orientation, no crossing triangles, labels once, caps planar",
            "volume: elements positive, boundary = labelled faces, labels present, caps planar, volume",
            "flows: outlets sum to the inlet",
        ],
        **(record or {}),
    }

    tmp = folder.parent / f".{name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        save_mesh(surf, tmp / "surface.vtp", compressor="lzma")
        for f in capped.faces:
            _write_stl(pts, tris[ids == f.id], tmp / f"{f.name}.stl")
        save_mesh(vm.to_grid(), tmp / "mesh.vtu", compressor="lzma")
        times["total_s"] = time.perf_counter() - t0
        case["times"] = {k: round(v, 3) for k, v in times.items()}
        (tmp / "case.json").write_text(json.dumps(case, indent=2) + "\n")
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return case
