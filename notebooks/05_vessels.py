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
import warnings

warnings.filterwarnings("ignore", category=DeprecationWarning)

from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.vessels import dataset_to_vessels, vessels_task
from ssm_lib.viz.notebook import sample_table, show_failures, show_image
from ssm_lib.viz.plotting import render_vessels

ctx = StageContext.from_notebook("vessels", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to trace, {ctx.reused} reused")

# %% [markdown]
# ## Every sample's vessels
# (the work is light: it runs in this process, one sample at a time)

# %%
arg = (k, max_length, min_length, ctx.key_parameters)
summaries, failed = ctx.run_samples(vessels_task, {s: arg for s in todo}, keys, workers=0)
sample_table([row for rows in summaries.values() for row in rows])

# %%
show_failures(failed)

# %% [markdown]
# ## The vessels on their scaled parents
# The first samples computed in this run, read back from their parts.

# %%
shown = list(summaries)[:12]
if shown:
    show_image(
        render_vessels(
            dataset_to_meshes(ctx.load("scale", samples=shown)),
            dataset_to_vessels(ctx.own("data", shown, keys)),
            ctx.views / "vessels.png",
        )
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
