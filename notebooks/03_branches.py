# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 03 · branches
#
# Maps each ostium loop onto the filled parent by nearest vertex, in loop order, labelled, oriented
# counter-clockwise in the (xi, eta) plane, with the (xi, eta) of its vertices.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
# Run settings, set by `ssm run` (not part of the entry id)
registry_dir: str = ""  # the registry folder (empty: $SSM_REGISTRY or ./registry)
output_dir: str = ""  # the temporary folder of the entry (empty: scratch, nothing registered)
input_ids: str = "{}"  # JSON {input stage: entry id} (empty: the latest entry of each input)
workers: int = 2  # local dask workers for the per-sample work (0: in this process)
scheduler: str = ""  # address of an existing dask scheduler (empty: start a local cluster)
max_failures: int = -1  # stop when more samples than this fail (-1: no limit)

# %%
import warnings

warnings.filterwarnings("ignore", category=DeprecationWarning)

import numpy as np
import pandas as pd

from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.branches import (
    branches_datasets,
    branches_job,
    branches_jobs,
    loops_in_plane,
)
from ssm_lib.viz.notebook import show_failures, show_image
from ssm_lib.viz.plotting import plot_parameter_plane

ctx = StageContext.from_notebook("branches", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to map, {ctx.reused} reused")
meshes = dataset_to_meshes(ctx.load("parameterize", samples=todo)) if todo else {}

# %% [markdown]
# ## Map every loop

# %%
jobs = branches_jobs(meshes, ctx.load("parent", "loops", samples=todo)) if todo else {}
done, failed = ctx.map_samples(branches_job, jobs)
pd.DataFrame(
    [
        {
            "sample": s,
            "branch": b,
            "vertices": len(ids),
            "max distance mm": d.max(),
            "eta": np.asarray(meshes[s]["eta"])[ids].mean().round(3),
        }
        for s, rows in done.items()
        for b, ids, d in rows
    ]
)

# %%
show_failures(failed)

# %% [markdown]
# ## The loops in the (xi, eta) plane

# %%
if done:
    show_image(
        plot_parameter_plane(
            {s: meshes[s] for s in done},
            loops_in_plane(done, meshes),
            ctx.views / "loops_plane.png",
        )
    )

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: branches_datasets(one, meshes, ctx.key_parameters), done, keys, failed)
