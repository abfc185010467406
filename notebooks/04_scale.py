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
# Scales each sample isotropically so its centerline length is `length_mm`, about its
# centerline's centroid. (xi, eta) are unchanged. "auto" (< 0) is a fixed reference length by
# kind of cohort (300 mm synthetic, 250 mm files: near their means), so that each sample's
# scaled shape is its own and a cohort can grow without rescaling every sample. 0 is the thesis's
# cohort mean: then every sample depends on all the others, and any change in the cohort
# recomputes every sample from this stage on.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
length_mm: float = (
    -1.0
)  # target centerline length in mm (<0: auto, a fixed reference; 0: the cohort mean)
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

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.scale import centerline_length_task, reference_length, scale_task
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("scale", globals())
target = reference_length(length_mm, ctx.entry("cohort").parameters.get("source", ""))
pooled = {}
if target == 0:  # the cohort mean: every sample's centerline length is needed
    # (the one pooled value of the per-sample stages; the workers read the lengths)
    lengths, _ = ctx.map_parts(
        centerline_length_task, {s: None for s in ctx.input_samples("parameterize")}
    )
    target = float(np.mean(list(lengths.values())))
    pooled = {"target_length_mm": repr(target)}
keys = ctx.sample_keys(cohort=pooled)
todo = ctx.to_run(keys)
print(
    f"target length {target:.1f} mm; {len(keys)} samples: {len(todo)} to scale, {ctx.reused} reused"
)

# %%
summaries, failed = ctx.run_samples(
    scale_task, {s: (target, ctx.key_parameters) for s in todo}, keys
)
sample_table(list(summaries.values()))

# %%
show_failures(failed)

# %% [markdown]
# ## Centerline lengths before and after, the centerlines overlaid (the thesis's Figure 3.10)
# The samples computed in this run (at most 24), read back from their parts.

# %%
shown = list(summaries)[:24]
if shown:
    records = show_figures(
        {
            "parameterize": ctx.load("parameterize", samples=shown),
            "scale": ctx.own("data", shown, keys),
        },
        ["fig3_10"],
        ctx.views,
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
