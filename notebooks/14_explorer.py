# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 14 · explorer
#
# The interactive principal-component explorer as one HTML file with no server and no network
# (`explorer.html`; `ssm run` copies it to `reports/explorer.html`): a slider per mode, the
# surface coloured by GSDF with the ostium contours, presets, and a sample picker showing any
# training sample and its reconstruction with n modes. `ssm explore` serves the same model in a
# trame app.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
n_modes: int = 5  # modes with a slider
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
from ssm_lib.viz.explorer import write_explorer

ctx = StageContext.from_notebook("explorer", globals())
model_ds = ctx.load("pca")
recon = ctx.load("reconstruct")
aligned = ctx.load("align")

# %%
path = write_explorer(
    model_ds, ctx.out / "explorer.html", n_modes=n_modes, reconstructions=recon, training=aligned
)
print(f"{path.name}: {path.stat().st_size / 1e6:.1f} MB")

# %%
ctx.write({}, samples=[str(s) for s in model_ds["sample"].values], failed={})
