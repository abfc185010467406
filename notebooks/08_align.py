# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 08 · align
#
# Generalized Procrustes analysis of the remeshed cohort: rotation and translation only (the scale
# was set by stage 04), until the Procrustes distance between successive means changes by less
# than `tol`; the reference shape is chosen by `seed`. The GSDF rides along unrotated; the head
# vessels (stage 05) follow their parent's rotation and translation. The remeshed cohort is read
# one sample at a time from its file, once per iteration, and the aligned one written the same
# way: the kernel never holds the cohort.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
tol: float = 1e-5  # tolerance on the Procrustes distance between successive means
seed: int = 0  # chooses the initial reference shape
max_iter: int = 100  # iterations at most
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

import json

from ssm_lib.io.chunk_cache import limit_chunk_cache
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.align import align_dataset, align_vessels

ctx = StageContext.from_notebook("align", globals())
limit_chunk_cache()  # the cohort's files are streamed: no 64 MB netCDF cache each
remeshed = ctx.open("remesh")  # lazily: read one sample at a time, never held whole

# %%
aligned = align_dataset(remeshed, tol=tol, max_iter=max_iter, random_state=seed)
print(
    f"reference {aligned.attrs['gpa_reference']}, {aligned.attrs['gpa_n_iter']} iterations, "
    f"converged: {aligned.attrs['gpa_converged']}"
)
print("Procrustes distance between successive means:", aligned.attrs["gpa_distances"])

# %% [markdown]
# ## The head vessels follow their parents' rotation and translation

# %%
vessels = align_vessels(ctx.load("vessels"), aligned)
print(f"{vessels.sizes['sample']} of {aligned.sizes['sample']} aligned samples have vessels")

# %% [markdown]
# ## Write the entry

# %%
aligned.attrs["parameters"] = json.dumps(ctx.parameters, sort_keys=True)
ctx.write(
    {"data": aligned, "vessels": vessels},
    samples=[str(s) for s in aligned["sample"].values],
    failed={},
)
remeshed.close()
print(aligned.drop_vars("shape"))
