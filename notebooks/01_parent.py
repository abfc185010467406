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
from ssm_lib.pipeline.steps.cohort import opened_aortas
from ssm_lib.pipeline.steps.parent import anatomy_cuts, parent_datasets, parent_job
from ssm_lib.synthetic.truth import parent_errors
from ssm_lib.viz.notebook import sample_table, show_failures, show_image
from ssm_lib.viz.plotting import render_parents

ctx = StageContext.from_notebook("parent", globals())
keys = (
    ctx.sample_keys()
)  # each sample's part key: its cohort part, this stage's parameters and code
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to cut, {ctx.reused} reused")
aortas = (
    opened_aortas(ctx.load("cohort", samples=todo), ctx.load("cohort", "ends", samples=todo))
    if todo
    else {}
)
cuts = anatomy_cuts(proximal_mm, distal_mm, ctx.entry("cohort").parameters.get("source", ""))
print(
    f"anatomical cuts: {cuts[0]:g} mm upstream of the first ostium, {cuts[1]:g} mm beyond the last (0: none)"
)

# %% [markdown]
# ## Cut every sample (in parallel; a sample that cannot be cut fails alone)

# %%
done, failed = ctx.map_samples(
    parent_job, {s: (s, a, user_parents, centerlines, cuts) for s, a in aortas.items()}
)
sample_table(
    [
        {
            "sample": s,
            "ostia": " ".join(lp.branch for lp in p.loops),
            "loop vertices": " ".join(str(len(lp.vertices)) for lp in p.loops),
            "filled points": p.filled.n_points - p.with_holes.n_points,
            "centerline mm": round(float(p.centerline.abscissa[-1]), 1),
            "uncut mm": round(p.landmarks.length_mm, 1) if p.landmarks else None,
            "cut at mm": " ".join(
                "-" if v != v else f"{v:.0f}" for v in p.landmarks.abscissa[[0, 3]]
            )
            if p.landmarks
            else None,
            "notes": "; ".join(p.notes),
        }
        for s, (p, _) in done.items()
    ]
)

# %%
show_failures(failed)

# %% [markdown]
# ## Against the synthetic ground truth
# Centerline: mean distance to the true parent centerline; each ostium loop: mean distance to the
# true ostium curve; the patch: distance to the true parent wall (all mm).

# %%
if done and "truth" in ctx.entry("cohort").datasets():
    truth = ctx.load("cohort", "truth", samples=list(done))
    errors = parent_errors({s: p for s, (p, _) in done.items()}, truth)
    display(errors.describe().T[["mean", "max"]])
    display(errors)
else:
    print("no ground truth: a cohort of real meshes")

# %% [markdown]
# ## The parents with holes, the patches (gold), the ostium loops and the landmarks (the thesis's Figure 3.9)
# Blue discs: the anatomical cuts; black points: the first and last ostia on the centerline.

# %%
if done:
    show_image(render_parents({s: p for s, (p, _) in done.items()}, ctx.views / "parents.png"))

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: parent_datasets(one, ctx.key_parameters), done, keys, failed)
