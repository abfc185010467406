# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 13 · figures
#
# The thesis's figures regenerated from the registry entries of this run (never recomputed): each a
# PNG for a paper and, where it helps, an interactive HTML, with an index page that says which
# entries each came from. `ssm run` copies them to `reports/figures/`; `ssm figures` does the same
# from the latest entries.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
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

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.figures import figures_from_entries
from ssm_lib.viz.notebook import show_linked_image

ctx = StageContext.from_notebook("figures", globals())

# %%
records, index = figures_from_entries({s: ctx.entry(s) for s in ctx.inputs}, ctx.out / "figures")
pd.DataFrame(
    [
        {
            "id": r["id"],
            "title": r["title"],
            "files": " ".join(r["files"]),
            "skipped": r.get("skipped") or "",
        }
        for r in records
    ]
).set_index("id")

# %%
for r in records:
    if not r.get("skipped"):
        show_linked_image(f"figures/{r['files'][0]}", width=700)  # beside the notebook

# %%
ctx.write({}, samples=[], failed={})
