"""Stage 01, parent: each sample's parent vessel cut and filled (:mod:`ssm_lib.geometry.parent`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.centerline import parent_centerline
from ssm_lib.geometry.parent import (
    extract_parent,
    patch_field,
    user_parent,
    with_vmtk_paths,
    without_ears,
)


def parent_job(job):
    """One sample of stage 01: (sample, OpenedAorta, user folder, centerline method) ->
    (Parent, outlet centre)."""
    import warnings

    from ssm_lib.errors import SampleError as _E

    sid, aorta, user_dir, method = job
    if method not in ("native", "vmtk"):
        raise _E(sid, f"unknown centerline method {method!r}", "use native or vmtk")
    if method == "vmtk":
        aorta = with_vmtk_paths(aorta, sid)
    outlet = next((e for e in aorta.ends if e.role == "outlet"), None)
    if outlet is None:
        raise _E(sid, "no descending outlet", "check the cohort stage's ends")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if user_dir:
            from pathlib import Path

            from ssm_lib.io.mesh_files import read_mesh

            folder = Path(user_dir)
            f, h = folder / f"{sid}_parent.vtp", folder / f"{sid}_parent_with_holes.vtp"
            if not (f.exists() and h.exists()):
                raise _E(
                    sid,
                    f"no user parent meshes {f.name} and {h.name} in {folder}",
                    "give both meshes, or leave user_parents empty for automatic cutting",
                )
            cl = parent_centerline(aorta)
            return without_ears(
                user_parent(sid, read_mesh(f), read_mesh(h), cl, aorta.branches)
            ), outlet.center
        return without_ears(extract_parent(aorta, sid)), outlet.center


def parent_datasets(done: dict, parameters: dict) -> dict:
    """The stage's datasets from ``{sample: (Parent, outlet centre)}``:

    - ``data``: the filled parents (ragged meshes) with the point field ``patch``;
    - ``holes``: the parents with holes;
    - ``loops``: each hole's ordered boundary loop (vertex ids into ``holes``, points in mm);
    - ``centerlines``: each parent centerline with radii, and the outlet centre;
    - ``branch_centerlines``: each arch branch's centerlines (one per vessel end), from the
      vessel's end inward (the ``vessels`` stage takes the head vessels from them).
    """
    import xarray as xr

    from ssm_lib.io.dataset import (
        branch_centerlines_to_dataset,
        centerlines_to_dataset,
        meshes_to_dataset,
        ostium_loops_to_dataset,
        set_provenance,
    )

    filled, holes, rows = {}, {}, []
    for sid, (par, _) in done.items():
        f = par.filled.copy()
        f.clear_data()
        f.point_data["patch"] = patch_field(par)
        filled[sid] = f
        h = par.with_holes.copy()
        h.clear_data()
        holes[sid] = h
        pts = np.asarray(h.points)
        rows += [
            lp._replace(vertices=np.asarray(lp.vertices), points=pts[lp.vertices])
            for lp in par.loops
        ]
    data = meshes_to_dataset(filled)
    data.attrs["title"] = "parent vessels, ostium holes filled (stage 01)"
    set_provenance(data, "parameters", parameters)
    set_provenance(data, "notes", {sid: par.notes for sid, (par, _) in done.items()})
    hds = meshes_to_dataset(holes)
    hds.attrs["title"] = "parent vessels with the ostium holes (stage 01)"
    loops = ostium_loops_to_dataset(rows)
    loops.attrs["title"] = "ostium loops: ordered boundary of each hole (stage 01)"
    cls = centerlines_to_dataset({sid: par.centerline for sid, (par, _) in done.items()})
    cls["outlet_center"] = (
        ("sample", "xyz"),
        np.array([o for _, o in done.values()], float).reshape(-1, 3),
        {"units": "mm", "long_name": "centre of the descending outlet"},
    )
    bcls = branch_centerlines_to_dataset(
        (sid, branch, cl)
        for sid, (par, _) in done.items()
        for branch, paths in par.branch_centerlines.items()
        for cl in paths
    )
    bcls.attrs["title"] = "arch-branch centerlines, one per vessel end (stage 01)"
    return {
        "data": data,
        "holes": hds,
        "loops": loops,
        "branch_centerlines": bcls,
        "centerlines": xr.Dataset(
            cls.data_vars, coords=cls.coords, attrs={"title": "parent centerlines (stage 01)"}
        ),
    }
