# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 01 · parent
#
# Cuts each arch branch off at its ostium (the curve where the surface is as near the branch's tube
# as the parent's), keeps the **parent with holes** and each hole's ordered boundary loop, and makes
# the **parent**: every hole filled with a patch that continues the parent wall. With `user_parents`
# set, the stage instead checks and records the user's own `<sample>_parent.vtp` and
# `<sample>_parent_with_holes.vtp`. Writes `data` (filled parents), `holes`, `loops`, `centerlines`.
#
# **The same anatomy in every sample.** Segmentations end wherever their authors stopped, so the
# parent is cut perpendicular to its centerline `proximal_mm` upstream of its first ostium and
# `distal_mm` beyond its last (the landmarks are in `centerlines`: `landmark_mm`,
# `landmark_point`). "auto" (< 0) is 45 and 170 mm for a cohort of files (the shortest of the
# shared real aortas reach 50 and 174 mm) and no cut for the synthetic cohort, whose ends are
# the generator's; 0 keeps that end whole.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
user_parents: str = ""  # a folder of the user own parent meshes (empty: cut automatically)
centerlines: str = "native"  # centerline method: native (refined medial paths) or vmtk
proximal_mm: float = -1.0  # cut this far upstream of the first ostium (0: keep the root; <0: auto)
distal_mm: float = -1.0  # cut this far beyond the last ostium (0: keep the end; <0: auto)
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
from ssm_lib.pipeline.steps.parent import anatomy_cuts, parent_task
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import sample_table, show_failures

ctx = StageContext.from_notebook("parent", globals())
keys = (
    ctx.sample_keys()
)  # each sample's part key: its cohort part, this stage's parameters and code
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to cut, {ctx.reused} reused")
cuts = anatomy_cuts(proximal_mm, distal_mm, ctx.entry("cohort").parameters.get("source", ""))
print(
    f"anatomical cuts: {cuts[0]:g} mm upstream of the first ostium, {cuts[1]:g} mm beyond the last (0: none)"
)

# %% [markdown]
# ## Cut every sample (in parallel; a sample that cannot be cut fails alone)

# %%
arg = (user_parents, centerlines, cuts, ctx.key_parameters)
summaries, failed = ctx.run_samples(parent_task, {s: arg for s in todo}, keys)
sample_table([r["row"] for r in summaries.values()])

# %%
show_failures(failed)

# %% [markdown]
# ## Against the synthetic ground truth
# Centerline: mean distance to the true parent centerline; each ostium loop: mean distance to the
# true ostium curve; the patch: distance to the true parent wall (all mm).

# %%
truth = [r["truth"] for r in summaries.values() if r["truth"] is not None]
if truth:
    errors = sample_table(truth)
    display(errors.describe().T[["mean", "max"]])
    display(errors)
else:
    print("no ground truth: a cohort of real meshes (or no sample computed in this run)")

# %% [markdown]
# ## The parents over their inputs, their centerlines with the landmarks, the holes (Figs. 3.2, 3.3, 3.6)
# The first samples computed in this run, read back from their parts.

# %%
shown = list(summaries)[:12]
if shown:
    records = show_figures(
        {
            "cohort": ctx.load("cohort", samples=shown),
            "parent": ctx.own("data", shown, keys),
            "centerlines": ctx.own("centerlines", shown, keys),
            "holes": ctx.own("holes", shown, keys).merge(
                ctx.own("loops", shown, keys), compat="override", combine_attrs="override"
            ),
        },
        ["fig3_2", "fig3_3", "fig3_6"],
        ctx.views,
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
