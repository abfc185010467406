"""Stage 06, gsdf: geodesic distance, membership and GSDF per sample (:mod:`ssm_lib.geometry.gsdf`), as the stage's datasets."""

from __future__ import annotations

import numpy as np

from ssm_lib.errors import SampleError
from ssm_lib.geometry.gsdf import gsdf_fields, with_gsdf


def gsdf_jobs(meshes: dict, loops_ds, method: str, edge_samples: int) -> dict:
    """Stage 06's job per scaled parent: ``{sample: (sample, mesh, [OstiumLoop], method,
    edge_samples)}``, its loops taken from the scaled loops dataset."""
    from ssm_lib.pipeline.steps.branches import loops_by_sample

    loops = loops_by_sample(loops_ds, meshes)
    return {s: (s, m, loops[s], method, edge_samples) for s, m in meshes.items()}


def gsdf_job(job):
    """One sample of stage 06: (sample, scaled parent, [OstiumLoop], method, edge samples) ->
    (mesh with gdf, membership, gsdf, info). A sample with fewer negative regions than ostia
    fails: its membership does not say where the branches leave."""
    sid, mesh, loops, method, edge_samples = job
    fields = gsdf_fields(mesh, loops, method, sid, edge_samples=edge_samples)
    info = fields["info"]
    if info["negative_regions"] != len(loops):
        raise SampleError(
            sid,
            f"{info['negative_regions']} negative regions for {len(loops)} ostia",
            "check the ostium loops of stage branches",
        )
    return with_gsdf(mesh, fields), info


def gsdf_datasets(done: dict, parameters: dict) -> dict:
    """``data``: the scaled parents with xi, eta, patch, gdf, membership, gsdf, and per sample
    the number of negative regions, of ostia and of membership/patch disagreements."""
    from ssm_lib.io.dataset import meshes_to_dataset, set_provenance

    data = meshes_to_dataset({s: m for s, (m, _) in done.items()})
    info = [i for _, i in done.values()]
    data["negative_regions"] = (
        "sample",
        np.array([i["negative_regions"] for i in info], dtype=np.int64),
        {"long_name": "connected regions with gsdf < 0"},
    )
    data["ostia"] = (
        "sample",
        np.array([i["n_loops"] for i in info], dtype=np.int64),
        {"long_name": "ostium loops"},
    )
    data["disagreements"] = (
        "sample",
        np.array(
            [
                -1 if i["disagreements"]["count"] is None else i["disagreements"]["count"]
                for i in info
            ],
            dtype=np.int64,
        ),
        {"long_name": "vertices where membership and the patch flag disagree (-1: no patch)"},
    )
    data.attrs["title"] = "geodesic signed distance to the ostia on the scaled parents (stage 06)"
    data.attrs["gsdf_method"] = parameters["method"]
    data.attrs["gsdf_convention"] = "gsdf = membership * gdf (mm): negative inside an ostium"
    set_provenance(data, "parameters", parameters)
    return {"data": data}


def gsdf_task(sample: str, inputs, arg):
    """Stage 06 for one sample, in a worker: ``arg`` = (method, edge samples, parameters) ->
    (its datasets, its summary row)."""
    from ssm_lib.io.dataset import dataset_to_meshes

    method, edge_samples, parameters = arg
    meshes = dataset_to_meshes(inputs.load("scale"))
    done = {
        sample: gsdf_job(
            gsdf_jobs(meshes, inputs.load("scale", "loops"), method, edge_samples)[sample]
        )
    }
    i = done[sample][1]
    row = {
        "sample": sample,
        "ostia": i["n_loops"],
        "negative regions": i["negative_regions"],
        "sources": i["n_sources"],
        "disagreements": i["disagreements"]["count"],
        "seconds": round(i["seconds_total"], 2),
    }
    return gsdf_datasets(done, parameters), row
