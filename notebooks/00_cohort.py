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
grid_mm: float = 1.0  # the synthetic surfaces' marching grid, mm (coarser: fewer vertices, faster)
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

from types import SimpleNamespace

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.cohort import cohort_items, cohort_task, opened_aortas
from ssm_lib.viz.notebook import sample_table, show_failures, show_image
from ssm_lib.viz.plotting import render_cohort

ctx = StageContext.from_notebook("cohort", globals())

# %% [markdown]
# ## Ingest every sample not ingested before (in parallel; a bad mesh fails alone)
# A sample is keyed by the hash of its file and sidecar (or of its generator parameters), the
# stage's parameters and code: one stored before under the same key is reused, not read again.
# Each worker reads its sample and stores its part in the registry; only a summary comes back.

# %%
func, items, sources, refused = cohort_items(**ctx.parameters)
keys = ctx.sample_keys(sources)
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to ingest, {ctx.reused} reused")
summaries, failed = ctx.run_samples(
    cohort_task, {s: (func, items[s], ctx.key_parameters) for s in todo}, keys
)
failed = dict(
    sorted({**{s: str(e.in_stage("cohort")) for s, e in refused.items()}, **failed}.items())
)
sample_table(list(summaries.values()))

# %%
show_failures(failed)

# %% [markdown]
# ## What was found: the surfaces with their ends (blue inlet, green outlet, red arch branches)
# The first samples computed in this run, read back from their parts.

# %%
shown = list(summaries)[:12]
if shown:
    aortas = opened_aortas(ctx.own("data", shown, keys), ctx.own("ends", shown, keys))
    show_image(
        render_cohort(
            {s: SimpleNamespace(mesh=a.mesh, aorta=a) for s, a in aortas.items()},
            ctx.views / "cohort.png",
        )
    )

# %% [markdown]
# ## Write the entry: the index of every sample's part

# %%
ctx.write_index(keys, failed)
