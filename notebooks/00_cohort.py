# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 00 · cohort
#
# Reads and validates the cohort's meshes (or synthesizes the default cohort), finds each vessel end
# (the boundary loops of open meshes; the end caps of closed ones, found from the interior skeleton
# and cut off), names them (inlet, outlet, BCA, LCCA, LSA in order along the arch) and crops whole
# aortas to the thorax. Writes the `cohort` entry: `data` (the opened meshes, ragged), `ends` (one
# row per vessel end) and, for the synthetic cohort, `truth` (its ground truth).
#
# Run by `ssm run`; run by hand it writes to `reports/scratch/cohort/` and registers nothing.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
source: str = "synthetic"  # "synthetic" (the embedded cohort) or a folder of VTP/VTK/STL/PLY/OBJ
n_synthetic: int = 24  # number of synthetic aortas
seed: int = 0  # seed of the synthetic cohort
ends: str = "open"  # synthetic vessel ends: "open" (cut) or "closed" (flat caps)
units: str = ""  # units of the meshes: mm, cm or m ("" refuses sizes that look like m or cm)
keep_largest: bool = False  # keep the largest component of a mesh with several (with a warning)
distal_cut: str = "auto"  # crop whole aortas: auto (above the first abdominal branch), none or mm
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


from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.cohort import build_cohort, cohort_datasets, cohort_items
from ssm_lib.viz.notebook import sample_table, show_failures, show_image
from ssm_lib.viz.plotting import render_cohort

ctx = StageContext.from_notebook("cohort", globals())

# %% [markdown]
# ## Ingest every sample not ingested before (in parallel; a bad mesh fails alone)
# A sample is keyed by the hash of its file and sidecar (or of its generator parameters), the
# stage's parameters and code: one stored before under the same key is reused, not read again.

# %%
_, _, sources, _ = cohort_items(**ctx.parameters)
keys = ctx.sample_keys(sources)
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to ingest, {ctx.reused} reused")
done, failed = build_cohort(**ctx.parameters, **ctx.parallel, only=todo, require_one=not ctx.reused)
sample_table([res.summary() for res, _ in done.values()])

# %%
show_failures(failed)

# %% [markdown]
# ## What was found: the surfaces with their ends (blue inlet, green outlet, red arch branches)

# %%
if done:
    show_image(render_cohort({s: r for s, (r, _) in done.items()}, ctx.views / "cohort.png"))

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: cohort_datasets(one, ctx.key_parameters), done, keys, failed)
