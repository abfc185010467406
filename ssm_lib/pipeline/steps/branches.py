"""Stage 03, branches: each ostium loop on the filled parent (:mod:`ssm_lib.geometry.branches`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.branches import map_loop, unwrap_loop_xi


def loops_by_sample(loops_ds, samples=None) -> dict[str, list]:
    """The ostium loops of a loops dataset (CF ragged, :func:`ssm_lib.io.dataset.
    dataset_to_ostium_loops`) grouped by sample, in loop order: ``{sample: [OstiumLoop]}``.
    With ``samples``, only those samples, and each of them (an empty list when it has none)."""
    from ssm_lib.io.dataset import dataset_to_ostium_loops

    out: dict[str, list] = {} if samples is None else {str(s): [] for s in samples}
    for lp in dataset_to_ostium_loops(loops_ds):
        if samples is None or lp.sample in out:
            out.setdefault(lp.sample, []).append(lp)
    return out


def branches_jobs(meshes: dict, loops_ds) -> dict:
    """Stage 03's job per filled parent: ``{sample: (sample, mesh, [(branch, loop points)])}``
    with the sample's loops from stage 01 (none: an empty list)."""
    loops = loops_by_sample(loops_ds, meshes)
    return {s: (s, m, [(lp.branch, lp.points) for lp in loops[s]]) for s, m in meshes.items()}


def branches_job(job):
    """One sample: (sample, filled parent with xi/eta, [(branch, loop points)]) ->
    [(branch, vertex ids, max distance)]."""
    sid, mesh, loops = job
    xi, eta = np.asarray(mesh["xi"]), np.asarray(mesh["eta"])
    return [(b, *map_loop(sid, b, pts, mesh, xi, eta)) for b, pts in loops]


def loops_in_plane(done: dict, meshes: dict) -> dict:
    """Stage 03's loops in the (xi, eta) plane, for a picture: ``{sample: [(branch, (xi,
    eta))]}`` with each loop's xi unwrapped so a loop across the seam is drawn in one piece."""
    out = {}
    for s, rows in done.items():
        xi, eta = np.asarray(meshes[s]["xi"]), np.asarray(meshes[s]["eta"])
        out[s] = [(b, (unwrap_loop_xi(xi[ids]), eta[ids])) for b, ids, _ in rows]
    return out


def branches_datasets(done: dict, meshes: dict, parameters: dict) -> dict:
    """``{"loops": loops on the filled parent, with loop_xi, loop_eta and loop_distance}``."""
    from ssm_lib.geometry.ostium import OstiumLoop
    from ssm_lib.io.dataset import ostium_loops_to_dataset, set_provenance

    rows, xi, eta, dist = [], [], [], []
    for sid, loops in done.items():
        m = meshes[sid]
        for b, ids, d in loops:
            rows.append(OstiumLoop(sid, b, ids, np.asarray(m.points)[ids]))
            xi.append(np.asarray(m["xi"])[ids])
            eta.append(np.asarray(m["eta"])[ids])
            dist.append(d)
    ds = ostium_loops_to_dataset(rows)

    def cat(a):
        return np.concatenate(a) if a else np.zeros(0)

    ds["loop_xi"] = ("loop_point", cat(xi), {"units": "rad", "long_name": "xi of each loop vertex"})
    ds["loop_eta"] = (
        "loop_point",
        cat(eta),
        {"units": "1", "long_name": "eta of each loop vertex"},
    )
    ds["loop_distance"] = (
        "loop_point",
        cat(dist),
        {"units": "mm", "long_name": "distance of the loop point to the vertex it was mapped to"},
    )
    ds.attrs["title"] = "ostium loops on the filled parent with (xi, eta) (stage 03)"
    set_provenance(ds, "parameters", parameters)
    return {"loops": ds}


def branches_task(sample: str, inputs, parameters):
    """Stage 03 for one sample, in a worker: its parameterized parent and its stage-01 loops ->
    (its datasets, one table row per loop)."""
    from ssm_lib.io.dataset import dataset_to_meshes

    meshes = dataset_to_meshes(inputs.load("parameterize"))
    rows = branches_job(branches_jobs(meshes, inputs.load("parent", "loops"))[sample])
    eta = np.asarray(meshes[sample]["eta"])
    table = [
        {
            "sample": sample,
            "branch": b,
            "vertices": len(ids),
            "max distance mm": float(d.max()),
            "eta": round(float(eta[ids].mean()), 3),
        }
        for b, ids, d in rows
    ]
    return branches_datasets({sample: rows}, meshes, parameters), table
