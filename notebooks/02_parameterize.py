# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 02 · parameterize
#
# (xi, eta) for every vertex of each filled parent: eta the abscissa along the centerline from the
# root (0 to 1), xi in [-pi, pi) the angle around it in a rotation-minimising frame (-pi towards
# the descending aorta at the root, clockwise looking downstream). Both are weighted harmonic
# functions with data on the two end loops only, so the map cannot fold where a projection would
# (the inner arch, the ends); the folded triangles are counted and must be 0.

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
from ssm_lib.pipeline.steps.parameterize import parameterize_task
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("parameterize", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to map, {ctx.reused} reused")

# %% [markdown]
# ## Map every sample (in parallel)

# %%
summaries, failed = ctx.run_samples(parameterize_task, {s: ctx.key_parameters for s in todo}, keys)
sample_table(list(summaries.values()))

# %%
show_failures(failed)

# %% [markdown]
# ## xi and eta on the surface, and the triangles in the (xi, eta) plane: none folds (Figs. 3.4, 3.5)
# The first sample computed in this run, read back from its part.

# %%
if summaries:
    shown = list(summaries)[:1]
    records = show_figures(
        {"parameterize": ctx.own("data", shown, keys)}, ["fig3_4", "fig3_5"], ctx.views
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
