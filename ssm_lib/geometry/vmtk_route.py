"""The thesis's VMTK route, kept as an option and as the reference to compare with.

``vmtk_centerlines`` runs ``vmtkCenterlines`` seeded by open-profile ids (the seeding that VMTK
caps the holes for: ``pointlist`` seeding at loop barycentres lets a line leak through a hole
with no warning, DESIGN.md) from the root inlet to every other end, then checks each line ends
at its target. ``vmtk_branch_route`` adds ``vmtkCenterlineAttributes`` (without which
``vmtkBranchMetrics`` segfaults), ``vmtkBranchExtractor``, ``vmtkBranchClipper`` and
``vmtkBranchMetrics``: the thesis's whole route, timed step by step.

VMTK can crash the process: callers run it where a crash fails one sample (a dask worker of
:func:`ssm_lib.pipeline.parallel.map_samples`, or :func:`run_isolated`).
"""

from __future__ import annotations

import time

import numpy as np

from ssm_lib.errors import SampleError


def _cap_centers(surface_vtk):
    """(profile id -> centre point) of the open profiles, in vtkvmtkCapPolyData's order."""
    from vmtk import vtkvmtk
    from vtk.util.numpy_support import vtk_to_numpy

    capper = vtkvmtk.vtkvmtkCapPolyData()
    capper.SetInputData(surface_vtk)
    capper.SetDisplacement(0.0)
    capper.SetInPlaneDisplacement(0.0)
    capper.Update()
    ids = capper.GetCapCenterIds()
    pts = vtk_to_numpy(capper.GetOutput().GetPoints().GetData())
    return np.array([pts[ids.GetId(k)] for k in range(ids.GetNumberOfIds())])


def vmtk_centerlines(
    surface, inlet_center, target_centers, sample: str = "", tolerance_mm: float = 5.0
):
    """VMTK centerlines from the inlet profile to each target profile (mm).

    ``surface``: an open pyvista PolyData; centres (3,) / (k, 3) of the ends' loops. Returns
    ``(lines, radii, seconds)``: one (n_i, 3) polyline per target, inlet to target, with the
    ``MaximumInscribedSphereRadius`` along it. Raises :class:`SampleError` when VMTK gives no
    line or a line that does not end within ``tolerance_mm`` of its target.
    """
    import pyvista as pv
    from vmtk import vmtkscripts

    vtk_surface = surface.triangulate().clean()
    centers = _cap_centers(vtk_surface)
    pick = [
        int(np.argmin(np.linalg.norm(centers - np.asarray(c), axis=1)))
        for c in [inlet_center, *target_centers]
    ]
    t0 = time.perf_counter()
    cl = vmtkscripts.vmtkCenterlines()
    cl.Surface = vtk_surface
    cl.SeedSelectorName = "profileidlist"
    cl.SourceIds = [pick[0]]
    cl.TargetIds = pick[1:]
    cl.AppendEndPoints = 1
    cl.Execute()
    seconds = time.perf_counter() - t0
    out = pv.wrap(cl.Centerlines)
    if out is None or out.n_cells != len(target_centers):
        raise SampleError(
            sample,
            f"VMTK gave {0 if out is None else out.n_cells} "
            f"centerlines for {len(target_centers)} targets",
            "use the native centerlines (parent.centerlines native)",
        )
    radius = np.asarray(out.point_data["MaximumInscribedSphereRadius"])
    lines, radii = [], []
    for k in range(out.n_cells):
        ids = out.get_cell(k).point_ids
        pts = np.asarray(out.points)[ids]
        if np.linalg.norm(pts[0] - inlet_center) > np.linalg.norm(pts[-1] - inlet_center):
            ids = ids[::-1]
            pts = pts[::-1]
        lines.append(pts)
        radii.append(radius[ids])
    # VMTK does not say which line went to which target: match by the line's last point.
    order, problems = [], []
    for t in target_centers:
        d = [np.linalg.norm(ln[-1] - t) for ln in lines]
        k = int(np.argmin(d))
        order.append(k)
        if d[k] > tolerance_mm:
            problems.append(
                f"the line to the end at {np.round(t, 1).tolist()} stops {d[k]:.1f} mm from it"
            )
    if problems or len(set(order)) != len(order):
        raise SampleError(
            sample,
            "VMTK centerline check failed: "
            + "; ".join(problems or ["two targets share one line"]),
            "use the native centerlines",
        )
    return [lines[k] for k in order], [radii[k] for k in order], seconds


def vmtk_branch_route(surface, inlet_center, target_centers, sample: str = "") -> dict:
    """The thesis's whole VMTK route on one surface, each step timed (s): centerlines,
    centerline attributes, branch extractor, branch clipper, branch metrics."""
    import pyvista as pv
    from vmtk import vmtkscripts

    times = {}
    t0 = time.perf_counter()
    lines, radii, times["centerlines"] = vmtk_centerlines(
        surface, inlet_center, target_centers, sample
    )
    # Rebuild the VMTK polyline set (one cell per line) for the downstream scripts.
    pts = np.vstack(lines)
    offs = np.cumsum([0] + [len(ln) for ln in lines])
    cells = np.concatenate([[len(ln), *range(offs[k], offs[k + 1])] for k, ln in enumerate(lines)])
    cl = pv.PolyData(pts, lines=cells)
    cl.point_data["MaximumInscribedSphereRadius"] = np.concatenate(radii)
    t = time.perf_counter()
    attrs = vmtkscripts.vmtkCenterlineAttributes()
    attrs.Centerlines = cl
    attrs.Execute()
    times["centerline_attributes"] = time.perf_counter() - t
    t = time.perf_counter()
    ext = vmtkscripts.vmtkBranchExtractor()
    ext.Centerlines = attrs.Centerlines
    ext.RadiusArrayName = "MaximumInscribedSphereRadius"
    ext.Execute()
    times["branch_extractor"] = time.perf_counter() - t
    t = time.perf_counter()
    clip = vmtkscripts.vmtkBranchClipper()
    clip.Surface = surface.triangulate().clean()
    clip.Centerlines = ext.Centerlines
    clip.RadiusArrayName = "MaximumInscribedSphereRadius"
    clip.GroupIdsArrayName = "GroupIds"
    clip.BlankingArrayName = "Blanking"
    clip.Execute()
    times["branch_clipper"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = vmtkscripts.vmtkBranchMetrics()
    metrics.Surface = clip.Surface
    metrics.Centerlines = ext.Centerlines
    metrics.AbscissasArrayName = "Abscissas"
    metrics.NormalsArrayName = "ParallelTransportNormals"
    metrics.RadiusArrayName = "MaximumInscribedSphereRadius"
    metrics.GroupIdsArrayName = "GroupIds"
    metrics.CenterlineIdsArrayName = "CenterlineIds"
    metrics.TractIdsArrayName = "TractIds"
    metrics.BlankingArrayName = "Blanking"
    metrics.Execute()
    times["branch_metrics"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - t0
    return {
        "lines": lines,
        "radii": radii,
        "times": times,
        "groups": int(len(np.unique(pv.wrap(clip.Surface).point_data["GroupIds"]))),
    }


def _isolated(conn, func, args):
    try:
        conn.send(("ok", func(*args)))
    except BaseException as exc:  # sent back to the parent, which re-raises it
        conn.send(("error", exc))
    conn.close()


def run_isolated(func, *args, sample: str = "", timeout: float = 600.0):
    """``func(*args)`` in a child process: a segfault or a hang there fails this sample with
    a clear error instead of killing the caller."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_isolated, args=(child, func, args))
    proc.start()
    child.close()
    status, value = "timeout", None
    if parent.poll(timeout):
        try:
            status, value = parent.recv()
        except EOFError:  # the child died before it could answer
            status = "crashed"
    proc.join(5)
    if proc.is_alive():
        proc.kill()
    if status == "ok":
        return value
    if status == "error":
        raise value
    raise SampleError(
        sample,
        f"VMTK {'timed out' if status == 'timeout' else 'crashed'} (exit code {proc.exitcode})",
        "use the native centerlines",
    )
