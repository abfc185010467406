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

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
user_parents: str = ""  # a folder of the user own parent meshes (empty: cut automatically)
centerlines: str = "native"  # centerline method: native (refined medial paths) or vmtk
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
from IPython.display import display

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.cohort import opened_aortas
from ssm_lib.pipeline.steps.parent import parent_datasets, parent_job
from ssm_lib.synthetic.truth import parent_errors
from ssm_lib.viz.notebook import show_failures, show_image
from ssm_lib.viz.plotting import render_parents

ctx = StageContext.from_notebook("parent", globals())
aortas = opened_aortas(ctx.load("cohort"), ctx.load("cohort", "ends"))

# %% [markdown]
# ## Cut every sample (in parallel; a sample that cannot be cut fails alone)

# %%
done, failed = ctx.map_samples(
    parent_job, {s: (s, a, user_parents, centerlines) for s, a in aortas.items()}
)
pd.DataFrame(
    [
        {
            "sample": s,
            "ostia": " ".join(lp.branch for lp in p.loops),
            "loop vertices": " ".join(str(len(lp.vertices)) for lp in p.loops),
            "filled points": p.filled.n_points - p.with_holes.n_points,
            "centerline mm": round(float(p.centerline.abscissa[-1]), 1),
            "notes": "; ".join(p.notes),
        }
        for s, (p, _) in done.items()
    ]
).set_index("sample")

# %%
show_failures(failed)

# %% [markdown]
# ## Against the synthetic ground truth
# Centerline: mean distance to the true parent centerline; each ostium loop: mean distance to the
# true ostium curve; the patch: distance to the true parent wall (all mm).

# %%
if "truth" in ctx.entry("cohort").datasets():
    errors = parent_errors({s: p for s, (p, _) in done.items()}, ctx.load("cohort", "truth"))
    display(errors.describe().T[["mean", "max"]])
    display(errors)
else:
    print("no ground truth: a cohort of real meshes")

# %% [markdown]
# ## The parents with holes, the patches (gold) and the ostium loops (the thesis's Figure 3.9)

# %%
show_image(render_parents({s: p for s, (p, _) in done.items()}, ctx.views / "parents.png"))

# %% [markdown]
# ## Write the entry

# %%
datasets = parent_datasets(done, ctx.parameters)
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["data"])
