# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 09 · pca
#
# The shape model: PCA over (x, y, z, GSDF) per grid point (GSDF weighted by `gsdf_weight`; both
# are mm), a randomized solver when the matrix is large. The variance table (the thesis's Figure
# 3.26 as numbers), and the model's evaluation as ShapeWorks defines it: compactness,
# generalization (leave-one-out) and specificity, in mm. For the synthetic cohort, each known
# factor against the first modes' scores.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
gsdf_weight: float = 1.0  # weight of the GSDF against the coordinates (both mm)
n_components: int = 0  # modes kept (0: all)
svd_solver: str = "auto"  # auto, full or randomized
specificity_samples: int = 200  # random shapes per mode count for the specificity
seed: int = 0  # random state of the solver and of the specificity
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

from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.pca import (
    factor_correlations,
    fit_shape_model,
    model_dataset,
    model_evaluation,
    variance_table,
)
from ssm_lib.viz.figures import show_figures

ctx = StageContext.from_notebook("pca", globals())
aligned = ctx.load("align")
dense = dataset_to_dense(aligned)
model = fit_shape_model(dense, gsdf_weight, n_components, svd_solver, seed)

# %% [markdown]
# ## Variance per mode and cumulative (the thesis's Figure 3.26 as numbers)

# %%
variance_table(model).head(15)

# %% [markdown]
# ## Evaluation: compactness, generalization (leave-one-out) and specificity

# %%
evaluation = model_evaluation(model, dense.shape, n_samples=specificity_samples, random_state=seed)
if evaluation.data_vars:
    display(evaluation.to_dataframe().head(15))
else:
    print(evaluation.attrs["note"])

# %% [markdown]
# ## Known factors of the synthetic cohort against the first modes

# %%
if "truth" in ctx.entry("cohort").datasets():
    display(factor_correlations(model, dense.sample_ids, ctx.load("cohort", "truth")))
else:
    print("a cohort of real meshes: no known factors")

# %% [markdown]
# ## Write the entry

# %%
model_ds = model_dataset(model, dense, aligned.attrs, ctx.parameters)
ctx.write({"data": model_ds, "evaluation": evaluation}, samples=dense.sample_ids, failed={})
print(model_ds)

# %% [markdown]
# ## Variance, modes and scores (the thesis's Figures 3.26 to 3.31, 3.34, 3.35)

# %%
records = show_figures(
    {"pca": model_ds, "evaluation": evaluation},
    ["fig3_26", "evaluation", "fig3_27", "fig3_28", "fig3_29", "fig3_30", "fig3_34", "fig3_35"],
    ctx.views,
)
