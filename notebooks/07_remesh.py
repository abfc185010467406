# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 07 · remesh
#
# Every sample on the same regular (xi, eta) grid (default 100 x 100): each grid node is located
# in the parent's own triangles in the (xi, eta) plane (the seam periodic) and x, y, z and the GSDF
# are interpolated barycentrically, so the remeshed points lie on the parent surface. Writes
# `data`: `shape(sample, vertex, feature)` with the grid's triangulation.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
n_xi: int = 100  # grid points around the vessel
n_eta: int = 100  # grid points along the vessel (both ends included)
landmarks: str = "ostia"  # ostia: each sample ostia moved to the cohort mean; none: the thesis map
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

from ssm_lib.io.chunk_cache import limit_chunk_cache
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.remesh import (
    CohortRows,
    check_landmarks,
    cohort_landmarks,
    landmarks_table,
    landmarks_task,
    remesh_datasets,
    remesh_task,
)
from ssm_lib.viz.figures import show_figures
from ssm_lib.viz.notebook import show_failures

ctx = StageContext.from_notebook("remesh", globals())
limit_chunk_cache()  # the cohort's files are streamed: no 64 MB netCDF cache each
check_landmarks(landmarks)
samples = ctx.input_samples("gsdf")  # each worker reads its own sample's gsdf part

# %% [markdown]
# ## Ostium landmarks
# With `landmarks = "ostia"`, each sample's (xi, eta) is moved (a turn in xi, a piecewise-linear
# map of eta, both monotone) so that its ostia (their xi centre and eta range) land where the
# cohort's are on average: the ostia then correspond across samples, and the mean shape has them.

# %%
own, failed = {}, {}
if landmarks == "ostia":
    own, failed = ctx.map_parts(landmarks_task, {s: None for s in samples})
target = cohort_landmarks(own) if own else None
landmarks_table(own, target)

# %% [markdown]
# ## Remesh every sample

# %%
jobs = {s: (n_xi, n_eta, target) for s in samples if s not in failed}
rows = CohortRows(list(jobs), n_xi, n_eta)  # each sample's values spooled to disk as it arrives
max_distance, remesh_failed = ctx.map_parts(remesh_task, jobs, keep=rows.put)
failed.update(remesh_failed)
pd.DataFrame({"max distance to the parent (mm)": max_distance})

# %%
show_failures(failed)

# %% [markdown]
# ## Write the entry

# %%
datasets = remesh_datasets(rows, max_distance, n_xi, n_eta, ctx.parameters)
ctx.write(datasets, samples=list(max_distance), failed=failed)  # read back one sample at a time
first = datasets["data"].isel(sample=slice(0, 1)).compute()  # the sample the figures show
rows.close()
print(datasets["data"])

# %% [markdown]
# ## The grid, the GSDF contours in (xi, eta), the remeshed rings (the thesis's Figures 3.21-3.23)

# %%
records = show_figures({"remesh": first}, ["fig3_21", "fig3_22", "fig3_23"], ctx.views)
