# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 12 · generate
#
# New shapes from mode weights in standard deviations (a warning past 3): by default each of the
# first `modes` modes at each of `sd_values`. Each is written as a mesh (VTP) carrying its GSDF,
# with the ostium contours (the GSDF zero level set) as polylines, and checked for plausibility
# (no self-intersection, a positive radius everywhere).

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
modes: int = 3  # the first modes to walk along
sd_values: str = "-2,-1,0,1,2"  # weights in standard deviations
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

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.generate import generate_along_modes, generated_dataset, sd_weights
from ssm_lib.shape.model import ShapeModel

ctx = StageContext.from_notebook("generate", globals())
model_ds = ctx.load("pca")
model = ShapeModel.from_dataset(model_ds)

# %%
shapes = generate_along_modes(
    model, model_ds, min(modes, model.n_components_), sd_weights(sd_values), ctx.out
)
pd.DataFrame([{k: v for k, v in s.items() if k != "mesh"} for s in shapes]).set_index("name")

# %% [markdown]
# ## Write the entry

# %%
ds = generated_dataset(shapes, ctx.parameters)
ctx.write({"data": ds}, samples=[s["name"] for s in shapes], failed={})
print(ds)
