"""Stage 01, parent: each sample's parent vessel cut and filled (:mod:`ssm_lib.geometry.parent`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.centerline import parent_centerline
from ssm_lib.geometry.parent import (
    LANDMARKS,
    extract_parent,
    patch_field,
    user_parent,
    with_vmtk_paths,
    without_ears,
)

#: the default anatomical cuts for a cohort of files (mm upstream of the first ostium, downstream
#: of the last): they fit the shortest of the 20 shared real aortas (saitta_0010's root reaches
#: 50 mm upstream of its BCA ostium, avt_D11's descending aorta 174 mm beyond its LSA ostium)
REAL_CUTS_MM = (45.0, 170.0)


def anatomy_cuts(proximal_mm: float, distal_mm: float, source: str) -> tuple[float, float]:
    """The parent stage's cuts in mm (0: keep that end whole). A negative value is "auto":
    :data:`REAL_CUTS_MM` for a cohort of files, whose samples end wherever their segmentation
    did, and none for the synthetic cohort, whose ends are the generator's (its ascending
    length is one of its known factors)."""
    auto = (0.0, 0.0) if source == "synthetic" else REAL_CUTS_MM
    return tuple(a if v < 0 else float(v) for v, a in zip((proximal_mm, distal_mm), auto))


def parent_job(job):
    """One sample of stage 01: (sample, OpenedAorta, user folder, centerline method, (proximal
    mm, distal mm)) -> (Parent, outlet centre)."""
    import warnings

    from ssm_lib.errors import SampleError as _E

    sid, aorta, user_dir, method, (proximal_mm, distal_mm) = job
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
        return without_ears(extract_parent(aorta, sid, proximal_mm, distal_mm)), outlet.center


def parent_datasets(done: dict, parameters: dict) -> dict:
    """The stage's datasets from ``{sample: (Parent, outlet centre)}``:

    - ``data``: the filled parents (ragged meshes) with the point field ``patch``;
    - ``holes``: the parents with holes;
    - ``loops``: each hole's ordered boundary loop (vertex ids into ``holes``, points in mm);
    - ``centerlines``: each parent centerline with radii, the outlet centre, and the landmarks
      it was cut at (``landmark_mm``, ``landmark_point``; NaN where an end was kept whole, and
      for user parents);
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
    cls = cls.assign_coords(landmark=list(LANDMARKS))
    marks = [par.landmarks for par, _ in done.values()]
    nan = np.full(len(LANDMARKS), np.nan)
    cls["landmark_mm"] = (
        ("sample", "landmark"),
        np.array([nan if m is None else m.abscissa for m in marks]).reshape(-1, len(LANDMARKS)),
        {
            "units": "mm",
            "long_name": "abscissa along the parent centerline before the anatomical cuts, "
            "from its root end",
        },
    )
    cls["landmark_point"] = (
        ("sample", "landmark", "xyz"),
        np.array([np.tile(nan, (3, 1)).T if m is None else m.points for m in marks]).reshape(
            -1, len(LANDMARKS), 3
        ),
        {"units": "mm", "long_name": "the landmark on the parent centerline"},
    )
    cls["uncut_length_mm"] = (
        "sample",
        np.array([np.nan if m is None else m.length_mm for m in marks]),
        {"units": "mm", "long_name": "parent centerline length before the anatomical cuts"},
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


def parent_task(sample: str, inputs, arg):
    """Stage 01 for one sample, in a worker: its opened aorta read from its cohort part, cut
    and filled (:func:`parent_job`); ``arg`` = (user folder, centerline method, cuts,
    parameters) -> (its datasets, {"row": its table row, "truth": its errors against the
    synthetic ground truth, or None})."""
    from ssm_lib.pipeline.steps.cohort import opened_aortas

    user_dir, method, cuts, parameters = arg
    aorta = opened_aortas(inputs.load("cohort"), inputs.load("cohort", "ends"))[sample]
    par, outlet = parent_job((sample, aorta, user_dir, method, cuts))
    row = {
        "sample": sample,
        "ostia": " ".join(lp.branch for lp in par.loops),
        "loop vertices": " ".join(str(len(lp.vertices)) for lp in par.loops),
        "filled points": par.filled.n_points - par.with_holes.n_points,
        "centerline mm": round(float(par.centerline.abscissa[-1]), 1),
        "uncut mm": round(par.landmarks.length_mm, 1) if par.landmarks else None,
        "cut at mm": " ".join("-" if v != v else f"{v:.0f}" for v in par.landmarks.abscissa[[0, 3]])
        if par.landmarks
        else None,
        "notes": "; ".join(par.notes),
    }
    truth = None
    if inputs.has("cohort", "truth"):
        from ssm_lib.synthetic.truth import parent_errors

        errors = parent_errors({sample: par}, inputs.load("cohort", "truth"))
        truth = {"sample": sample, **errors.iloc[0].to_dict()} if len(errors) else None
    return parent_datasets({sample: (par, outlet)}, parameters), {"row": row, "truth": truth}
