# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 05 · vessels
#
# The head vessels as geometry: for each arch branch, its centerline from the ostium outward with
# the radius of the maximal inscribed sphere at each point, resampled to `k` points spread evenly
# over its length, and its takeoff (the ostium's centroid and normal, the angle to the parent
# centerline). A vessel runs to `max_length` mm, the end of the segmentation or its first
# division, whichever comes first, and fails its sample when shorter than `min_length` mm (lengths
# in the input's mm). The result is scaled as stage 04 scaled its parent.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
k: int = 24  # points per vessel, spread evenly over its length
max_length: float = 40.0  # mm, the longest a vessel runs from its ostium
min_length: float = 5.0  # mm, a shorter vessel fails its sample
# Run settings, set by `ssm run` (not part of the entry id)
registry_dir: str = ""  # the registry folder (empty: $SSM_REGISTRY or ./registry)
output_dir: str = ""  # the temporary folder of the entry (empty: scratch, nothing registered)
input_ids: str = "{}"  # JSON {input stage: entry id} (empty: the latest entry of each input)
workers: int = 2  # local dask workers for the per-sample work (0: in this process)
scheduler: str = ""  # address of an existing dask scheduler (empty: start a local cluster)
max_failures: int = -1  # stop when more samples than this fail (-1: no limit)

# %%
import functools

import pandas as pd

from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.vessels import vessels_datasets, vessels_job, vessels_jobs
from ssm_lib.viz.notebook import show_failures, show_image
from ssm_lib.viz.plotting import render_vessels

ctx = StageContext.from_notebook("vessels", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to trace, {ctx.reused} reused")
scaled = ctx.load("scale", samples=todo) if todo else None
jobs = (
    vessels_jobs(
        ctx.load("parent", "loops", samples=todo),
        ctx.load("parent", "branch_centerlines", samples=todo),
        ctx.load("parent", "centerlines", samples=todo),
        scaled,
    )
    if todo
    else {}
)

# %% [markdown]
# ## Every sample's vessels
# (the work is light: it runs in this process)

# %%
job = functools.partial(vessels_job, k=k, max_length=max_length, min_length=min_length)
done, failed = ctx.map_samples(job, jobs, workers=0)
pd.DataFrame(
    [
        {
            "sample": s,
            "branch": b,
            "length mm": round(v.length, 1),
            "stop": v.stop,
            "takeoff deg": round(v.takeoff_angle, 1),
            "radius mm (first, last)": f"{v.radius[0]:.1f}, {v.radius[-1]:.1f}",
            "shared ostium": v.shared,
        }
        for s, vs in done.items()
        for b, v in vs.items()
    ]
)

# %%
show_failures(failed)

# %% [markdown]
# ## The vessels on their scaled parents

# %%
if done:
    show_image(render_vessels(dataset_to_meshes(scaled), done, ctx.views / "vessels.png"))

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: vessels_datasets(one, k, ctx.key_parameters), done, keys, failed)
