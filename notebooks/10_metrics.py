# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 10 · metrics
#
# Clinical measurements of every sample, in its own mm (before scaling), from its parent
# centerline, ostium loops and head vessels: the largest diameter of the ascending aorta, the
# arch and the descending aorta and where it lies, the arch's height and width (Ou et al. 2004)
# and type (I/II/III), each segment's tortuosity, the centerline's curvature and torsion, the
# spacing and area of the ostia, the bovine flag and the vessels' takeoff angles (definitions and
# sources: `ssm_lib.geometry.morphometrics`). Then each metric's correlation with the first
# modes' scores: what a mode means clinically. Writes `data` (sample x metric) and `correlation`.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
n_modes: int = 5  # modes whose scores the metrics are correlated with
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

from IPython.display import display

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.metrics import (
    metrics_dataset,
    mode_correlations,
    ranges_table,
    sample_metrics,
)
from ssm_lib.viz.fig_model import correlation_heatmap
from ssm_lib.viz.notebook import show_image

ctx = StageContext.from_notebook("metrics", globals())
values = sample_metrics(
    ctx.load("parent", "centerlines"),
    ctx.load("parent", "loops"),
    ctx.load("parent"),
    ctx.load("cohort", "ends"),
    ctx.load("scale"),
    ctx.load("vessels"),
)
data = metrics_dataset(values, ctx.parameters)
display(data["value"].to_pandas().round(2))

# %% [markdown]
# ## The cohort's ranges, against published ones where there are

# %%
ranges_table(data).round(3)

# %% [markdown]
# ## Each metric against the first modes' scores (Pearson r)

# %%
model = ctx.load("pca")
corr = mode_correlations(data, model, n_modes)
display(corr["r"].to_pandas().round(2))
show_image(correlation_heatmap(corr, ctx.views / "metric_mode_correlation.png"))

# %% [markdown]
# ## Write the entry

# %%
ctx.write({"data": data, "correlation": corr}, samples=list(values), failed={})
print(data)
