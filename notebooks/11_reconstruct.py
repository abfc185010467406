# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 11 · reconstruct
#
# Every sample rebuilt from its first n modes, n = 0 (the mean) to `max_modes`, and all: mean and
# largest point distance, GSDF error, and the ostium boundary error (the Hausdorff distance between
# the GSDF zero level sets of the original and of the reconstruction), all in mm.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
keep_shapes: str = "1,2,3,5,10"  # mode counts whose reconstructed shapes are drawn (and all)
shape_samples: int = 0  # samples whose reconstructed shapes are also stored (first; -1: all)
max_modes: int = 30  # the errors are measured with 0 .. max_modes modes, and all (0: every count)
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
from ssm_lib.pipeline.steps.pca import shapes_of_model
from ssm_lib.pipeline.steps.reconstruct import (
    kept_mode_counts,
    reconstruction_dataset,
    whole_fidelity,
    whole_fidelity_jobs,
    whole_fidelity_task,
)
from ssm_lib.shape.model import ShapeModel
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import show_failures

ctx = StageContext.from_notebook("reconstruct", globals())
model_ds = ctx.load("pca")
model = ShapeModel.from_dataset(model_ds)
aligned = ctx.load("align")
dense = dataset_to_dense(aligned)
shapes = shapes_of_model(model_ds, dense, ctx.load("align", "vessels"))

# %%
recon = reconstruction_dataset(
    model,
    dense,
    kept_mode_counts(keep_shapes, model.n_components_),
    shapes,
    shape_samples,
    max_modes,
)
errors = [v for v in recon.data_vars if v.endswith("_error") or v.startswith("error_")]
recon[errors].mean("sample").to_dataframe()

# %% [markdown]
# ## Whole-aorta surfaces from all modes against their inputs
# Each training sample's surface (parent and head vessels, joined) against its own opened mesh of
# stage 00 in the model's frame, cut to the same ends: the symmetric surface distance (mm), and
# how far each tube's seam lies from the model's GSDF zero contour (Hausdorff, mm).

# %%
fidelity = None
if shapes.slots:
    # on the workers, each reading its own sample's input mesh and scale factor
    rows, failed = ctx.map_parts(
        whole_fidelity_task, whole_fidelity_jobs(model, shapes, model_ds, aligned)
    )
    show_failures(failed)
    fidelity = whole_fidelity(shapes.sample_ids, shapes.slots, rows, failed)
    display(fidelity.to_dataframe().unstack("slot").round(3))
else:
    print("a parent-only model (pca vessels=none): no whole-aorta surfaces")

# %% [markdown]
# ## Write the entry

# %%
ctx.write(
    {"data": recon, **({"whole": fidelity} if fidelity is not None else {})},
    samples=shapes.sample_ids,
    failed={},
)
print(recon)

# %% [markdown]
# ## Reconstruction with n modes, geometry and GSDF (the thesis's Figures 3.32 and 3.33)

# %%
records = show_figures({"reconstruct": recon, "pca": model_ds}, ["fig3_32", "fig3_33"], ctx.views)
