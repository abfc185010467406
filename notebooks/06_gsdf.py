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


from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.gsdf import gsdf_datasets, gsdf_job, gsdf_jobs
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("gsdf", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to compute, {ctx.reused} reused")
meshes = dataset_to_meshes(ctx.load("scale", samples=todo)) if todo else {}

# %% [markdown]
# ## GDF, membership and GSDF of every sample

# %%
loops = ctx.load("scale", "loops", samples=todo) if todo else None
done, failed = ctx.map_samples(
    gsdf_job, gsdf_jobs(meshes, loops, method, edge_samples) if todo else {}
)
sample_table(
    [
        {
            "sample": s,
            "ostia": i["n_loops"],
            "negative regions": i["negative_regions"],
            "sources": i["n_sources"],
            "disagreements": i["disagreements"]["count"],
            "seconds": round(i["seconds_total"], 2),
        }
        for s, (_, i) in done.items()
    ]
)

# %%
show_failures(failed)

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: gsdf_datasets(one, ctx.key_parameters), done, keys, failed)

# %% [markdown]
# ## GDF, membership and GSDF on the surface and in (xi, eta) (the thesis's Figures 3.14 to 3.20)

# %%
if done:
    records = show_figures(
        {"gsdf": gsdf_datasets(done, ctx.parameters)["data"]},
        ["fig3_14", "fig3_15", "fig3_17", "fig3_18", "fig3_19", "fig3_20"],
        ctx.views,
    )
