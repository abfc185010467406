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

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.branches import branches_task
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("branches", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to map, {ctx.reused} reused")

# %% [markdown]
# ## Map every loop (in parallel over the samples)

# %%
summaries, failed = ctx.run_samples(branches_task, {s: ctx.key_parameters for s in todo}, keys)
sample_table([row for rows in summaries.values() for row in rows])

# %%
show_failures(failed)

# %% [markdown]
# ## The loops on their parents (Fig. 3.9)
# The first samples computed in this run, read back from their parts.

# %%
shown = list(summaries)[:6]
if shown:
    meshes = ctx.load("parameterize", samples=shown)
    loops = ctx.own("loops", shown, keys)
    records = show_figures(
        {"branches": meshes.merge(loops, compat="override", combine_attrs="override")},
        ["fig3_9"],
        ctx.views,
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
