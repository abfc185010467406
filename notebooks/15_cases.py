# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Stage 15 · cases
#
# Whole aortas drawn from the whole-aorta model (mode weights standard normal, truncated at
# `sd_limit`), each made into a CFD case: the capped surface with VMTK's face labels
# (`CellEntityIds`: wall 1, inlet 2, outlets 3 and up), one STL per face, a volume mesh (tetrahedra,
# and `layers` of boundary-layer prisms along the wall) at
# `edge_size` (gmsh) with its quality, and `case.json` with the boundary conditions (steady inlet
# flow, Murray's split, a three-element Windkessel per outlet). Implausible draws are rejected,
# counted and never written. `ssm sample` makes the same cases outside the registry.

# %% tags=["parameters"]
# Parameters (papermill injects a cell after this one)
n: int = 2  # cases to make
seed: int = 0  # seed of the draws
modes: int = 0  # modes drawn (0 for all)
sd_limit: float = 3.0  # truncation of each mode weight, in standard deviations
edge_size: float = 1.0  # target edge size of the volume mesh (mm)
extension: float = 0.0  # flow extensions at every end, in radii (0 for none)
layers: int = 3  # boundary-layer prisms along the wall (0 for none)
first_layer: float = 0.0  # the first layer's height (mm; 0: a tenth of edge_size), growth 1.2
inlet_flow: float = 5.0  # steady inlet flow (L/min)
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

import pandas as pd
import pyvista as pv

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.steps.cases import cases_dataset, sample_cases, summary_lines
from ssm_lib.shape.model import ShapeModel

ctx = StageContext.from_notebook("cases", globals())
model_ds = ctx.load("pca")
model = ShapeModel.from_dataset(model_ds)

# %%
summary = sample_cases(
    model,
    model_ds,
    n,
    ctx.out / "cases",
    seed=seed,
    modes=modes,
    sd_limit=sd_limit,
    edge_size=edge_size,
    extension=extension,
    layers=layers,
    first_layer=first_layer,
    bc={"inlet_flow_l_min": inlet_flow},
    model_id=f"pca/{ctx.entry('pca').id}",
    workers=ctx.parallel["workers"],
    scheduler=ctx.parallel["scheduler"],
)
print("\n".join(summary_lines(summary)))
pd.DataFrame(
    [{"case": c["name"], **c["mesh"], **c["times"]} for c in summary["accepted"].values()]
).set_index("case") if summary["accepted"] else None

# %% [markdown]
# ## The first case, its faces and its boundary conditions

# %%
if summary["accepted"]:
    import matplotlib.pyplot as plt

    from ssm_lib.viz.fig_cases import case_picture

    first = next(iter(summary["accepted"].values()))
    surface = pv.read(ctx.out / "cases" / first["name"] / "surface.vtp")
    img = case_picture(surface, first["faces"], title=first["name"])
    plt.imsave(ctx.out / "case_faces.png", img)
    plt.figure(figsize=(img.shape[1] / 100, img.shape[0] / 100))
    plt.imshow(img)
    plt.axis("off")
    plt.show()
    print(json.dumps(first["boundary_conditions"]["outlets"], indent=1)[:3000])

# %% [markdown]
# ## Write the entry

# %%
ds = cases_dataset(summary, ctx.parameters)
ctx.write({"data": ds}, samples=list(summary["accepted"]), failed=summary["rejected"])
print(ds)
