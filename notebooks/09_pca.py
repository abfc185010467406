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
#
# The whole-aorta model (`vessels="all"`, the default) appends the head vessels of stage 05,
# aligned with their parents in stage 08: `k` points per slot with x, y, z and the radius, the
# coordinates weighted by `vessel_weight` and the radii by `radius_weight`. Each block (parent,
# vessel centerline, vessel radius) is then reported on its own. `vessels="none"` is the
# thesis's model of the parent grid alone.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
gsdf_weight: float = 1.0  # weight of the GSDF against the coordinates (both mm)
vessels: str = "all"  # head vessels in the model: all (every slot all samples have) or none
vessel_weight: float = 1.0  # weight of the vessel centerline points against the parent's
radius_weight: float = 1.0  # weight of the vessel radii against the parent's coordinates
n_components: int = 0  # modes kept (0: all)
svd_solver: str = "auto"  # auto, full or randomized
specificity_samples: int = 200  # random shapes per mode count for the specificity
specificity_candidates: int = 16  # nearest by RMS distance searched exactly (0: every shape)
seed: int = 0  # random state of the solver and of the specificity
bootstrap: int = 200  # bootstrap refits for the modes' stability (0: none)
stability_modes: int = 10  # modes whose stability is measured
evaluation_modes: int = 30  # most modes the evaluation curves reach (0: all, n - 2)
loo_samples: int = 100  # shapes left out one at a time in the evaluation and stability (0: all)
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

from ssm_lib.io.chunk_cache import limit_chunk_cache
from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.pca import (
    as_float32,
    factor_correlations,
    fit_shape_model,
    known_factors,
    model_dataset,
    model_evaluation,
    model_shapes,
    variance_table,
)
from ssm_lib.shape.evaluation import block_evaluation, left_out_subset, loo_errors
from ssm_lib.shape.stability import mode_stability, stability_dataset
from ssm_lib.viz.fig_model import stability_figure
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import show_failures, show_image

ctx = StageContext.from_notebook("pca", globals())
limit_chunk_cache()  # the cohort's files are streamed: no 64 MB netCDF cache each
aligned = ctx.open("align")  # lazily: each sample read once, into the model's data matrix
dense = dataset_to_dense(aligned, lazy=True)
shapes = model_shapes(dense, ctx.load("align", "vessels"), vessels)
aligned.close()
print(
    f"{len(shapes.sample_ids)} samples; the parent grid's {shapes.n_parent} rows"
    + (f" and {shapes.k} points per vessel of {', '.join(shapes.slots)}" if shapes.slots else "")
)
show_failures(shapes.dropped)
model = fit_shape_model(
    shapes, gsdf_weight, n_components, svd_solver, seed, vessel_weight, radius_weight
)
shapes = as_float32(shapes)  # the evaluation's cohort, at the registry's precision: half the bytes

# %% [markdown]
# ## Variance per mode and cumulative (the thesis's Figure 3.26 as numbers)

# %%
variance_table(model).head(15)

# %% [markdown]
# ## Evaluation: compactness, generalization (leave-one-out) and specificity

# %%
# On a large cohort the leave-one-out fits leave out loo_samples shapes evenly spaced, not all;
# the specificity looks for a random shape's nearest among its specificity_candidates nearest
# by RMS distance, which the scores give without a mesh.
left_out = left_out_subset(len(shapes.X), loo_samples)
# the leave-one-out reconstructions, once for the curves and the blocks below
loo = (
    loo_errors(shapes.X, evaluation_modes or None, model, left_out) if len(shapes.X) >= 3 else None
)
evaluation = model_evaluation(
    model,
    shapes.X,
    n_samples=specificity_samples,
    candidates=specificity_candidates,
    random_state=seed,
    max_modes=evaluation_modes,
    left_out=left_out,
    loo=loo,
)
if evaluation.data_vars:
    display(evaluation.to_dataframe().head(15))
else:
    print(evaluation.attrs["note"])

# %% [markdown]
# ## Per block: parent, vessel centerline and vessel radius (mm)
# Variance explained (fraction of each block's own variance), reconstruction error of the
# training shapes and leave-one-out generalization, against the number of modes.

# %%
blocks = block_evaluation(
    model, shapes.X, max_modes=evaluation_modes or None, samples=left_out, loo=loo
)
display(blocks.to_dataframe().unstack("block").head(12))

# %% [markdown]
# ## Modes you can trust: stability and how many rise above noise
# Each full-data mode's angle to its match (up to sign and order) in `bootstrap` refits on
# resampled cohorts and in every leave-one-out refit; the broken-stick and parallel-analysis
# counts of the modes worth interpreting (`ssm_lib.shape.stability`).

# %%
stability = None
if bootstrap > 0 and len(shapes.X) >= 4:
    st = mode_stability(
        model,
        shapes.X,
        stability_modes,
        n_boot=bootstrap,
        random_state=seed,
        left_out=left_out,
        gram=None if loo is None else loo.gram,  # the leave-one-out's: computed once
    )
    stability = stability_dataset(st, model)
    display(stability.to_dataframe().round(3))
    print(
        f"modes worth interpreting: {st.n_broken_stick} (broken stick), "
        f"{st.n_parallel} (parallel analysis)"
    )
    show_image(stability_figure(stability, ctx.views / "stability.png"))
else:
    print("no stability: bootstrap = 0 or fewer than 4 samples")

# %% [markdown]
# ## Known factors of the synthetic cohort against the first modes

# %%
if "truth" in ctx.entry("cohort").datasets():
    factors = known_factors(ctx.entry("cohort"), shapes.sample_ids)
    display(factor_correlations(model, shapes.sample_ids, factors))
else:
    print("a cohort of real meshes: no known factors")

# %% [markdown]
# ## Write the entry

# %%
model_ds = model_dataset(model, dense, aligned.attrs, ctx.parameters, shapes)
if stability is not None:  # the explorers show each mode's stability beside its name
    model_ds["loo_angle_median"] = stability["loo_angle_median"].reindex(mode=model_ds["mode"])
ctx.write(
    {"data": model_ds, "evaluation": evaluation, "blocks": blocks}
    | ({"stability": stability} if stability is not None else {}),
    samples=shapes.sample_ids,
    failed=shapes.dropped,
)
del shapes  # the figures draw from the model: the cohort's matrix is let go first
print(model_ds)

# %% [markdown]
# ## Variance, modes and scores (the thesis's Figures 3.26 to 3.31, 3.34, 3.35)

# %%
records = show_figures(
    {"pca": model_ds, "evaluation": evaluation},
    ["fig3_26", "evaluation", "fig3_27", "fig3_28", "fig3_29", "fig3_30", "fig3_34", "fig3_35"],
    ctx.views,
)
