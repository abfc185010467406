# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 06 · gsdf
#
# The geodesic distance on each scaled parent from its ostium loops (`gdf`, mm; pygeodesic's exact
# method by default, the heat method or a hybrid as options), the membership from point-in-polygon
# in the (xi, eta) plane, seam-safe (-1 inside an ostium, 0 on its loop, +1 outside), cross-checked
# with the patch flags of stage 01, and the **GSDF** = membership x GDF. Every sample must have as
# many negative regions as ostia.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
method: str = "exact"  # geodesic method: exact (pygeodesic), heat (potpourri3d) or hybrid
edge_samples: int = 3  # extra sources on each loop edge (0: loop vertices only)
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
from ssm_lib.pipeline.steps.gsdf import gsdf_task
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("gsdf", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to compute, {ctx.reused} reused")

# %% [markdown]
# ## GDF, membership and GSDF of every sample

# %%
arg = (method, edge_samples, ctx.key_parameters)
summaries, failed = ctx.run_samples(gsdf_task, {s: arg for s in todo}, keys)
sample_table(list(summaries.values()))

# %%
show_failures(failed)

# %% [markdown]
# ## GDF, membership and GSDF on the surface and in (xi, eta) (the thesis's Figures 3.14 to 3.20)
# The first sample computed in this run, read back from its part.

# %%
if summaries:
    shown = list(summaries)[:1]
    records = show_figures(
        {
            "gsdf": ctx.own("data", shown, keys).merge(
                ctx.load("scale", "loops", samples=shown),
                compat="override",
                combine_attrs="override",
            )
        },
        ["fig3_14", "fig3_15", "fig3_17", "fig3_18", "fig3_19", "fig3_20"],
        ctx.views,
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
