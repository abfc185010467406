# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 02 · parameterize
#
# (xi, eta) for every vertex of each filled parent: eta the abscissa along the centerline from the
# root (0 to 1), xi in [-pi, pi) the angle around it in a rotation-minimising frame (-pi towards
# the descending aorta at the root, clockwise looking downstream). Both are weighted harmonic
# functions with data on the two end loops only, so the map cannot fold where a projection would
# (the inner arch, the ends); the folded triangles are counted and must be 0.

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

import numpy as np

from ssm_lib.io.dataset import dataset_to_centerlines, dataset_to_meshes
from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.parameterize import parameterize_job, parameterized_datasets
from ssm_lib.viz.notebook import sample_table, show_failures, show_image
from ssm_lib.viz.plotting import plot_parameter_plane, render_field

ctx = StageContext.from_notebook("parameterize", globals())
keys = ctx.sample_keys()
todo = ctx.to_run(keys)
print(f"{len(keys)} samples: {len(todo)} to map, {ctx.reused} reused")
parents = dataset_to_meshes(ctx.load("parent", samples=todo)) if todo else {}
if todo:
    cls = ctx.load("parent", "centerlines", samples=todo)
    centerlines = dataset_to_centerlines(cls)
    outlets = dict(zip(map(str, cls["sample"].values), cls["outlet_center"].values))

# %% [markdown]
# ## Parameterize every sample

# %%
done, failed = ctx.map_samples(
    parameterize_job, {s: (s, m, centerlines[s], outlets[s]) for s, m in parents.items()}
)
sample_table([{"sample": s, **p.summary()} for s, (_, p) in done.items()])

# %%
show_failures(failed)

# %% [markdown]
# ## xi and eta on the surface (the thesis's Figure 3.4)

# %%
meshes = {s: m for s, (m, _) in done.items()}
if meshes:
    show_image(render_field(meshes, "xi", ctx.views / "xi.png", cmap="hsv", clim=(-np.pi, np.pi)))
    show_image(render_field(meshes, "eta", ctx.views / "eta.png", cmap="viridis", clim=(0, 1)))

# %% [markdown]
# ## The triangles in the (xi, eta) plane (the thesis's Figure 3.5): none folds

# %%
if meshes:
    show_image(plot_parameter_plane(meshes, {}, ctx.views / "plane.png"))

# %% [markdown]
# ## Write the entry

# %%
ctx.write_samples(lambda one: parameterized_datasets(one, ctx.key_parameters), done, keys, failed)
