"""Stage 02, parameterize: (xi, eta) per parent vertex (:mod:`ssm_lib.geometry.parameterize`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.errors import SampleError
from ssm_lib.geometry.parameterize import parameterize


def parameterize_job(job):
    """One sample of stage 02: (sample, filled parent, Centerline, outlet centre) ->
    (mesh with ``xi`` and ``eta``, Parameterization). A folded map fails the sample."""
    sid, mesh, cl, outlet = job
    p = parameterize(mesh, cl, outlet, sid)
    if p.flipped:
        raise SampleError(
            sid,
            f"{p.flipped} triangles ({100 * p.flipped_fraction:.3f} %) "
            "fold over in the (xi, eta) plane",
            "check the parent mesh for folds or spikes (stage parent)",
        )
    out = mesh.copy()
    out.point_data["xi"] = p.xi
    out.point_data["eta"] = p.eta
    return out, p


def parameterized_datasets(done: dict, parameters: dict) -> dict:
    """``{"data": meshes with xi, eta, patch and per-sample flipped counts}``."""
    from ssm_lib.io.dataset import meshes_to_dataset, set_provenance

    data = meshes_to_dataset({sid: m for sid, (m, _) in done.items()})
    data["flipped_triangles"] = (
        "sample",
        np.array([p.flipped for _, p in done.values()], dtype=np.int64),
        {"long_name": "triangles folded over in the (xi, eta) plane"},
    )
    data["flipped_fraction"] = (
        "sample",
        np.array([p.flipped_fraction for _, p in done.values()]),
        {"long_name": "fraction of folded triangles", "units": "1"},
    )
    data["centerline_length"] = (
        "sample",
        np.array([p.length for _, p in done.values()]),
        {"units": "mm", "long_name": "length that eta = 1 stands for"},
    )
    data.attrs["title"] = "parent vessels with (xi, eta) (stage 02)"
    data.attrs["eta_max"] = 1.0
    data.attrs["xi_convention"] = (
        "xi in [-pi, pi): -pi towards the descending aorta at the root, "
        "increasing clockwise looking downstream, carried by an RMF"
    )
    set_provenance(data, "parameters", parameters)
    return {"data": data}


def parameterize_task(sample: str, inputs, parameters):
    """Stage 02 for one sample, in a worker: its filled parent and centerline read from its
    parent part -> (its datasets, its summary row)."""
    from ssm_lib.io.dataset import dataset_to_centerlines, dataset_to_meshes

    mesh = dataset_to_meshes(inputs.load("parent"))[sample]
    cls = inputs.load("parent", "centerlines")
    cl = dataset_to_centerlines(cls)[sample]
    done = {sample: parameterize_job((sample, mesh, cl, cls["outlet_center"].values[0]))}
    return parameterized_datasets(done, parameters), {"sample": sample, **done[sample][1].summary()}
