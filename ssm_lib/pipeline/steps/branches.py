"""Stage 03, branches: each ostium loop on the filled parent (:mod:`ssm_lib.geometry.branches`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.branches import map_loop

PARAMETERS: dict = {}


def branches_job(job):
    """One sample: (sample, filled parent with xi/eta, [(branch, loop points)]) ->
    [(branch, vertex ids, max distance)]."""
    sid, mesh, loops = job
    xi, eta = np.asarray(mesh["xi"]), np.asarray(mesh["eta"])
    return [(b, *map_loop(sid, b, pts, mesh, xi, eta)) for b, pts in loops]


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
    cat = (lambda a: np.concatenate(a) if a else np.zeros(0))
    ds["loop_xi"] = ("loop_point", cat(xi), {"units": "rad", "long_name": "xi of each loop vertex"})
    ds["loop_eta"] = ("loop_point", cat(eta), {"units": "1", "long_name": "eta of each loop vertex"})
    ds["loop_distance"] = ("loop_point", cat(dist),
                           {"units": "mm", "long_name": "distance of the loop point to the vertex "
                            "it was mapped to"})
    ds.attrs["title"] = "ostium loops on the filled parent with (xi, eta) (stage 03)"
    set_provenance(ds, "parameters", parameters)
    return {"loops": ds}
