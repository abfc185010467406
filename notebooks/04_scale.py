# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 04 · scale
#
# Scales each sample isotropically so its centerline length is the cohort mean (or `length_mm`),
# about its centerline's centroid. (xi, eta) are unchanged.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
length_mm: float = 0.0  # target centerline length in mm (0: the cohort mean)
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

import pandas as pd

from ssm_lib.geometry.scale import scale_factors
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.scale import scale_inputs, scaled_datasets
from ssm_lib.viz.figures import show_figures

ctx = StageContext.from_notebook("scale", globals())
param = ctx.load("parameterize")
loops = ctx.load("branches", "loops")
meshes, centerlines, lengths = scale_inputs(param, loops, ctx.load("parent", "centerlines"))

# %%
factors, target = scale_factors(lengths, length_mm)
print(f"target length {target:.1f} mm")
pd.DataFrame({"length mm": lengths, "factor": factors})

# %% [markdown]
# ## Write the entry

# %%
datasets = scaled_datasets(meshes, loops, centerlines, lengths, factors, target, ctx.parameters)
ctx.write(datasets, samples=list(meshes), failed={})
print(datasets["data"])

# %% [markdown]
# ## Centerline lengths before and after, the centerlines overlaid (the thesis's Figure 3.10)

# %%
records = show_figures({"parameterize": param, "scale": datasets["data"]}, ["fig3_10"], ctx.views)
