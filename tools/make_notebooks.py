"""Write the stage notebooks 01 to 12 (run once after editing; notebooks are committed without
outputs). Kept so a notebook's cells can be reviewed and regenerated as code."""

from pathlib import Path

import nbformat as nbf

NB = Path(__file__).resolve().parent.parent / "notebooks"
md = nbf.v4.new_markdown_cell
code = nbf.v4.new_code_cell

RUN = """# Run settings, set by `ssm run` (not part of the entry id)
registry_dir: str = ""  # the registry folder (empty: $SSM_REGISTRY or ./registry)
output_dir: str = ""  # the temporary folder of the entry (empty: a scratch folder, nothing is registered)
input_ids: str = "{}"  # JSON {input stage: entry id} (empty: the latest entry of each input)
workers: int = 2  # local dask workers for the per-sample work (0: in this process)
scheduler: str = ""  # address of an existing dask scheduler (empty: start a local cluster)
max_failures: int = -1  # stop when more samples than this fail (-1: no limit)"""

HEAD = """import warnings

warnings.filterwarnings("ignore", category=DeprecationWarning)

import numpy as np
import pandas as pd
from IPython.display import Image, display

from ssm_lib.pipeline.context import StageContext
from ssm_lib.pipeline.parallel import map_samples

run = dict(workers=workers, scheduler=scheduler or None,
           max_failures=None if max_failures < 0 else max_failures)"""


def params(own: str) -> nbf.NotebookNode:
    text = "# Parameters (papermill injects a cell after this one)\n" + (own + "\n" if own else "") + RUN
    return code(text, metadata={"tags": ["parameters"]})


def write(name, cells):
    nb = nbf.v4.new_notebook()
    for k, c in enumerate(cells):  # stable ids: regenerating changes nothing
        c.id = f"{name.split('_')[0]}-{k:02d}"
    nb.cells = cells
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbf.write(nb, NB / name)


write("01_parent.ipynb", [
    md("""# Stage 01 · parent

Cuts each arch branch off at its ostium (the curve where the surface is as near the branch's tube
as the parent's), keeps the **parent with holes** and each hole's ordered boundary loop, and makes
the **parent**: every hole filled with a patch that continues the parent wall. With `user_parents`
set, the stage instead checks and records the user's own `<sample>_parent.vtp` and
`<sample>_parent_with_holes.vtp`. Writes `data` (filled parents), `holes`, `loops`, `centerlines`."""),
    params('user_parents: str = ""  # a folder of the user own parent meshes (empty: cut automatically)\n'
           'centerlines: str = "native"  # centerline method: native (refined medial paths) or vmtk'),
    code(HEAD + """
from ssm_lib.pipeline.steps.cohort import opened_aortas
from ssm_lib.pipeline.steps.parent import parent_datasets, parent_job
from ssm_lib.viz.plotting import render_parents

ctx = StageContext("parent", registry_dir, output_dir, input_ids)
parameters = dict(user_parents=user_parents, centerlines=centerlines)
aortas = opened_aortas(ctx.load("cohort"), ctx.load("cohort", "ends"))"""),
    md("## Cut every sample (in parallel; a sample that cannot be cut fails alone)"),
    code("""done, failed = map_samples(parent_job, {s: (s, a, user_parents, centerlines)
                                        for s, a in aortas.items()},
                           desc="parent", stage="parent", **run)
pd.DataFrame([{"sample": s, "ostia": " ".join(lp.branch for lp in p.loops),
               "loop vertices": " ".join(str(len(lp.vertices)) for lp in p.loops),
               "filled points": p.filled.n_points - p.with_holes.n_points,
               "centerline mm": round(float(p.centerline.abscissa[-1]), 1),
               "notes": "; ".join(p.notes)} for s, (p, _) in done.items()]).set_index("sample")"""),
    code("""pd.DataFrame({"error": failed}) if failed else print("no sample failed")"""),
    md("""## Against the synthetic ground truth
Centerline: mean distance to the true parent centerline; each ostium loop: mean distance to the
true ostium curve; the patch: distance to the true parent wall (all mm)."""),
    code("""from ssm_lib.synthetic.truth import parent_errors

if "truth" in ctx.entry("cohort").datasets():
    truth = ctx.load("cohort", "truth")
    errors = parent_errors({s: p for s, (p, _) in done.items()}, truth)
    display(errors.describe().T[["mean", "max"]])
    display(errors)
else:
    print("no ground truth: a cohort of real meshes")"""),
    md("## The parents with holes, the patches (gold) and the ostium loops (the thesis's Figure 3.9)"),
    code("""picture = render_parents({s: p for s, (p, _) in done.items()}, ctx.out / "parents.png")
display(Image(filename=str(picture)))"""),
    md("## Write the entry"),
    code("""datasets = parent_datasets(done, parameters)
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["data"])"""),
])

write("02_parameterize.ipynb", [
    md("""# Stage 02 · parameterize

(xi, eta) for every vertex of each filled parent: eta the abscissa along the centerline from the
root (0 to 1), xi in [-pi, pi) the angle around it in a rotation-minimising frame (-pi towards
the descending aorta at the root, clockwise looking downstream). Both are weighted harmonic
functions with data on the two end loops only, so the map cannot fold where a projection would
(the inner arch, the ends); the folded triangles are counted and must be 0."""),
    params(""),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_centerlines
from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.pipeline.steps.parameterize import parameterize_job, parameterized_datasets
from ssm_lib.viz.plotting import plot_parameter_plane, render_field

ctx = StageContext("parameterize", registry_dir, output_dir, input_ids)
parameters = {}
parents = dataset_to_meshes(ctx.load("parent"))
cls = ctx.load("parent", "centerlines")
centerlines = dataset_to_centerlines(cls)
outlets = dict(zip(map(str, cls["sample"].values), cls["outlet_center"].values))"""),
    md("## Parameterize every sample"),
    code("""done, failed = map_samples(parameterize_job,
                           {s: (s, m, centerlines[s], outlets[s]) for s, m in parents.items()},
                           desc="parameterize", stage="parameterize", **run)
pd.DataFrame([{"sample": s, **p.summary()} for s, (_, p) in done.items()]).set_index("sample")"""),
    code("""pd.DataFrame({"error": failed}) if failed else print("no sample failed")"""),
    md("## xi and eta on the surface (the thesis's Figure 3.4)"),
    code("""meshes = {s: m for s, (m, _) in done.items()}
display(Image(filename=str(render_field(meshes, "xi", ctx.out / "xi.png", cmap="hsv",
                                        clim=(-np.pi, np.pi)))))
display(Image(filename=str(render_field(meshes, "eta", ctx.out / "eta.png", cmap="viridis",
                                        clim=(0, 1)))))"""),
    md("## The triangles in the (xi, eta) plane (the thesis's Figure 3.5): none folds"),
    code("""display(Image(filename=str(plot_parameter_plane(meshes, {}, ctx.out / "plane.png"))))"""),
    md("## Write the entry"),
    code("""datasets = parameterized_datasets(done, parameters)
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["data"])"""),
])

write("03_branches.ipynb", [
    md("""# Stage 03 · branches

Maps each ostium loop onto the filled parent by nearest vertex, in loop order, labelled, oriented
counter-clockwise in the (xi, eta) plane, with the (xi, eta) of its vertices."""),
    params(""),
    code(HEAD + """
from ssm_lib.geometry.branches import unwrap_loop_xi
from ssm_lib.pipeline.steps.branches import branches_datasets, branches_job
from ssm_lib.io.dataset import dataset_to_meshes, dataset_to_ostium_loops
from ssm_lib.viz.plotting import plot_parameter_plane

ctx = StageContext("branches", registry_dir, output_dir, input_ids)
parameters = {}
meshes = dataset_to_meshes(ctx.load("parameterize"))
loops = {}
for lp in dataset_to_ostium_loops(ctx.load("parent", "loops")):
    if lp.sample in meshes:
        loops.setdefault(lp.sample, []).append((lp.branch, lp.points))"""),
    md("## Map every loop"),
    code("""done, failed = map_samples(branches_job, {s: (s, meshes[s], loops.get(s, [])) for s in meshes},
                           desc="branches", stage="branches", **run)
pd.DataFrame([{"sample": s, "branch": b, "vertices": len(ids), "max distance mm": d.max(),
               "eta": np.asarray(meshes[s]["eta"])[ids].mean().round(3)}
              for s, rows in done.items() for b, ids, d in rows])"""),
    code("""pd.DataFrame({"error": failed}) if failed else print("no sample failed")"""),
    md("## The loops in the (xi, eta) plane"),
    code("""plane = {s: [(b, (unwrap_loop_xi(np.asarray(meshes[s]["xi"])[ids]), np.asarray(meshes[s]["eta"])[ids]))
             for b, ids, _ in rows] for s, rows in done.items()}
display(Image(filename=str(plot_parameter_plane({s: meshes[s] for s in done}, plane,
                                                ctx.out / "loops_plane.png"))))"""),
    md("## Write the entry"),
    code("""datasets = branches_datasets(done, meshes, parameters)
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["loops"])"""),
])

write("04_scale.ipynb", [
    md("""# Stage 04 · scale

Scales each sample isotropically so its centerline length is the cohort mean (or `length_mm`),
about its centerline's centroid. (xi, eta) are unchanged."""),
    params('length_mm: float = 0.0  # target centerline length in mm (0: the cohort mean)'),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_centerlines
from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.geometry.scale import scale_factors
from ssm_lib.pipeline.steps.scale import scaled_datasets

ctx = StageContext("scale", registry_dir, output_dir, input_ids)
parameters = dict(length_mm=length_mm)
param = ctx.load("parameterize")
meshes = dataset_to_meshes(param)
loops = ctx.load("branches", "loops")
with_loops = set(map(str, loops["loop_sample"].values))
meshes = {s: m for s, m in meshes.items() if s in with_loops}
centerlines = dataset_to_centerlines(ctx.load("parent", "centerlines"))
lengths = dict(zip(map(str, param["sample"].values), param["centerline_length"].values.tolist()))
lengths = {s: lengths[s] for s in meshes}
failed = {}"""),
    code("""factors, target = scale_factors(lengths, length_mm)
print(f"target length {target:.1f} mm")
pd.DataFrame({"length mm": lengths, "factor": factors})"""),
    md("## Centerline lengths before and after (the thesis's Figure 3.10)"),
    code("""import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(7, 3))
x = np.arange(len(lengths))
ax.bar(x - 0.2, list(lengths.values()), 0.4, label="before")
ax.bar(x + 0.2, [lengths[s] * factors[s] for s in lengths], 0.4, label="after")
ax.set_xticks(x, list(lengths), rotation=90, fontsize=6)
ax.set_ylabel("centerline length (mm)")
ax.legend()
fig.tight_layout()
fig.savefig(ctx.out / "scaling.png", dpi=110)"""),
    md("## Write the entry"),
    code("""datasets = scaled_datasets(meshes, loops, centerlines, lengths, factors, target, parameters)
ctx.write(datasets, samples=list(meshes), failed=failed)
print(datasets["data"])"""),
])


FIGS = """from ssm_lib.viz.figures import write_figures

def show_figures(inputs, ids, folder="figures"):
    records = write_figures(inputs, ctx.out / folder, figures=ids, html=False)
    for r in records:
        if r.get("skipped"):
            print(r["id"], "skipped:", r["skipped"])
        else:
            print(r["id"], r["title"])
            display(Image(filename=str(ctx.out / folder / r["files"][0])))
    return records"""

write("05_gsdf.ipynb", [
    md("""# Stage 05 · gsdf

The geodesic distance on each scaled parent from its ostium loops (`gdf`, mm; pygeodesic's exact
method by default, the heat method or a hybrid as options), the membership from point-in-polygon
in the (xi, eta) plane, seam-safe (-1 inside an ostium, 0 on its loop, +1 outside), cross-checked
with the patch flags of stage 01, and the **GSDF** = membership x GDF. Every sample must have as
many negative regions as ostia."""),
    params('method: str = "exact"  # geodesic method: exact (pygeodesic), heat (potpourri3d) or hybrid\n'
           'edge_samples: int = 3  # extra sources on each loop edge (0: loop vertices only)'),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_meshes, dataset_to_ostium_loops
from ssm_lib.pipeline.steps.gsdf import gsdf_datasets, gsdf_job

ctx = StageContext("gsdf", registry_dir, output_dir, input_ids)
parameters = dict(method=method, edge_samples=edge_samples)
meshes = dataset_to_meshes(ctx.load("scale"))
loops = {}
for lp in dataset_to_ostium_loops(ctx.load("scale", "loops")):
    loops.setdefault(lp.sample, []).append(lp)"""),
    md("## GDF, membership and GSDF of every sample"),
    code("""done, failed = map_samples(gsdf_job, {s: (s, m, loops.get(s, []), method, edge_samples)
                                       for s, m in meshes.items()},
                           desc="gsdf", stage="gsdf", **run)
pd.DataFrame([{"sample": s, "ostia": i["n_loops"], "negative regions": i["negative_regions"],
               "sources": i["n_sources"], "disagreements": i["disagreements"]["count"],
               "seconds": round(i["seconds_total"], 2)} for s, (_, i) in done.items()]).set_index("sample")"""),
    code("""pd.DataFrame({"error": failed}) if failed else print("no sample failed")"""),
    md("## Write the entry"),
    code("""datasets = gsdf_datasets(done, parameters)
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["data"])"""),
    md("## GDF, membership and GSDF on the surface and in (xi, eta), with the zero level set (the thesis's Figures 3.14 to 3.20)"),
    code(FIGS + """

_ = show_figures({"gsdf": datasets["data"]}, ["fig3_14", "fig3_15", "fig3_17", "fig3_18", "fig3_19", "fig3_20"])"""),
])


write("06_remesh.ipynb", [
    md("""# Stage 06 · remesh

Every sample on the same regular (xi, eta) grid (default 100 x 100): each grid node is located
in the parent's own triangles in the (xi, eta) plane (the seam periodic) and x, y, z and the GSDF
are interpolated barycentrically, so the remeshed points lie on the parent surface. Writes
`data`: `shape(sample, vertex, feature)` with the grid's triangulation."""),
    params('n_xi: int = 100  # grid points around the vessel\n'
           'n_eta: int = 100  # grid points along the vessel (both ends included)\n'
           'landmarks: str = "ostia"  # ostia: move each sample ostia to the cohort mean place in (xi, eta); none: the thesis map'),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_meshes
from ssm_lib.geometry.remesh import cohort_landmarks, ostium_landmarks
from ssm_lib.pipeline.steps.remesh import remesh_job, remeshed_dataset

ctx = StageContext("remesh", registry_dir, output_dir, input_ids)
parameters = dict(n_xi=n_xi, n_eta=n_eta, landmarks=landmarks)
meshes = dataset_to_meshes(ctx.load("gsdf"))"""),
    md("""## Ostium landmarks
With `landmarks = "ostia"`, each sample's (xi, eta) is moved (a turn in xi, a piecewise-linear
map of eta, both monotone) so that its ostia (their xi centre and eta range) land where the
cohort's are on average: the ostia then correspond across samples, and the mean shape has them."""),
    code("""if landmarks not in ("ostia", "none"):
    raise ValueError(f"landmarks must be ostia or none, not {landmarks!r}")
own, no_landmarks = {}, {}
for s, m in meshes.items() if landmarks == "ostia" else []:
    try:
        own[s] = ostium_landmarks(m, s)
    except ValueError as exc:  # a SampleError: this sample fails, the others go on
        no_landmarks[s] = str(exc)
meshes = {s: m for s, m in meshes.items() if s not in no_landmarks}
target = cohort_landmarks(own) if own else None
pd.DataFrame(own, index=["xi centre", "eta lowest", "eta highest"]).T.assign(
    **{"cohort xi": target[0], "cohort lo": target[1], "cohort hi": target[2]}) if own else print("no landmarks")"""),
    md("## Remesh every sample"),
    code("""done, failed = map_samples(remesh_job, {s: (s, m, n_xi, n_eta, target) for s, m in meshes.items()},
                           desc="remesh", stage="remesh", **run)
failed.update(no_landmarks)
pd.DataFrame({"max distance to the parent (mm)": {s: r.max_distance for s, r in done.items()}})"""),
    code("""pd.DataFrame({"error": failed}) if failed else print("no sample failed")"""),
    md("## Write the entry"),
    code("""datasets = {"data": remeshed_dataset({s: r.values for s, r in done.items()}, n_xi, n_eta,
                                     max_distance={s: r.max_distance for s, r in done.items()},
                                     attrs={"parameters": parameters})}
ctx.write(datasets, samples=list(done), failed=failed)
print(datasets["data"])"""),
    md("## The grid, the GSDF contours in (xi, eta) and the remeshed rings (the thesis's Figures 3.21 to 3.23)"),
    code(FIGS + """

_ = show_figures({"remesh": datasets["data"]}, ["fig3_21", "fig3_22", "fig3_23"])"""),
])

write("07_align.ipynb", [
    md("""# Stage 07 · align

Generalized Procrustes analysis of the remeshed cohort: rotation and translation only (the scale
was set by stage 04), until the Procrustes distance between successive means changes by less
than `tol`; the reference shape is chosen by `seed`. The GSDF rides along unrotated."""),
    params('tol: float = 1e-5  # tolerance on the Procrustes distance between successive means\n'
           'seed: int = 0  # chooses the initial reference shape\n'
           'max_iter: int = 100  # iterations at most'),
    code(HEAD + """
from ssm_lib.pipeline.steps.align import align_dataset

ctx = StageContext("align", registry_dir, output_dir, input_ids)
parameters = dict(tol=tol, seed=seed, max_iter=max_iter)
remeshed = ctx.load("remesh")"""),
    code("""aligned = align_dataset(remeshed, tol=tol, max_iter=max_iter, random_state=seed)
print(f"reference {aligned.attrs['gpa_reference']}, {aligned.attrs['gpa_n_iter']} iterations, "
      f"converged: {aligned.attrs['gpa_converged']}")
print("Procrustes distance between successive means:", aligned.attrs["gpa_distances"])"""),
    md("## Write the entry"),
    code("""aligned.attrs["parameters"] = __import__("json").dumps(parameters, sort_keys=True)
samples = [str(s) for s in aligned["sample"].values]
ctx.write({"data": aligned}, samples=samples, failed={})
print(aligned)"""),
])

write("08_pca.ipynb", [
    md("""# Stage 08 · pca

The shape model: PCA over (x, y, z, GSDF) per grid point (GSDF weighted by `gsdf_weight`; both
are mm), a randomized solver when the matrix is large. The variance table (the thesis's Figure
3.26 as numbers), and the model's evaluation as ShapeWorks defines it: compactness,
generalization (leave-one-out) and specificity, in mm. For the synthetic cohort, each known
factor against the first modes' scores."""),
    params('gsdf_weight: float = 1.0  # weight of the GSDF against the coordinates (both mm)\n'
           'n_components: int = 0  # modes kept (0: all)\n'
           'svd_solver: str = "auto"  # auto, full or randomized\n'
           'specificity_samples: int = 200  # random shapes per mode count for the specificity\n'
           'seed: int = 0  # random state of the solver and of the specificity'),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.shape.model import ShapeModel
from ssm_lib.pipeline.steps.pca import evaluation_dataset, factor_correlations, variance_table

ctx = StageContext("pca", registry_dir, output_dir, input_ids)
parameters = dict(gsdf_weight=gsdf_weight, n_components=n_components, svd_solver=svd_solver,
                  specificity_samples=specificity_samples, seed=seed)
aligned = ctx.load("align")
dense = dataset_to_dense(aligned)
if len(dense.sample_ids) < 2:
    raise ValueError(f"a shape model needs at least 2 samples; this cohort has "
                     f"{len(dense.sample_ids)} after the earlier stages")
model = ShapeModel(n_components=n_components or None, gsdf_weight=gsdf_weight,
                   svd_solver=svd_solver, random_state=seed).fit(dense.shape)"""),
    md("## Variance per mode and cumulative (the thesis's Figure 3.26 as numbers)"),
    code("""table = variance_table(model)
table.head(15)"""),
    md("## Evaluation: compactness, generalization (leave-one-out) and specificity"),
    code("""import xarray as xr

if len(dense.sample_ids) >= 3:  # leave-one-out needs a model of at least 2 others
    evaluation = evaluation_dataset(model, dense.shape, n_samples=specificity_samples, random_state=seed)
    display(evaluation.to_dataframe().head(15))
else:
    evaluation = xr.Dataset(attrs={"note": "fewer than 3 samples: no leave-one-out evaluation"})
    print(evaluation.attrs["note"])"""),
    md("## Known factors of the synthetic cohort against the first modes"),
    code("""if "truth" in ctx.registry.entry("cohort", "latest").datasets():
    display(factor_correlations(model, dense.sample_ids, ctx.registry.entry("cohort", "latest")
                                .open_dataset("truth")))
else:
    print("a cohort of real meshes: no known factors")"""),
    md("## Write the entry"),
    code("""model_ds = model.to_dataset(dense.sample_ids, xi=dense.coords.get("xi"), eta=dense.coords.get("eta"),
                            grid_faces=dense.grid_faces,
                            attrs={"n_xi": aligned.attrs["n_xi"], "n_eta": aligned.attrs["n_eta"],
                                   "parameters": parameters})
ctx.write({"data": model_ds, "evaluation": evaluation}, samples=dense.sample_ids, failed={})
print(model_ds)"""),
    md("## Variance, modes and scores (the thesis's Figures 3.26 to 3.31, 3.34, 3.35)"),
    code(FIGS + """

_ = show_figures({"pca": model_ds, "evaluation": evaluation},
                 ["fig3_26", "evaluation", "fig3_27", "fig3_28", "fig3_29", "fig3_30", "fig3_34", "fig3_35"])"""),
])

write("09_reconstruct.ipynb", [
    md("""# Stage 09 · reconstruct

Every sample rebuilt from its first n modes, n = 0 (the mean) to all: mean and largest point
distance, GSDF error, and the ostium boundary error (the Hausdorff distance between the GSDF zero
level sets of the original and of the reconstruction), all in mm."""),
    params('keep_shapes: str = "1,2,3,5,10"  # mode counts whose reconstructed shapes are stored (and all)'),
    code(HEAD + """
from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.shape.model import ShapeModel
from ssm_lib.pipeline.steps.reconstruct import reconstruction_dataset

ctx = StageContext("reconstruct", registry_dir, output_dir, input_ids)
parameters = dict(keep_shapes=keep_shapes)
model_ds = ctx.load("pca")
model = ShapeModel.from_dataset(model_ds)
dense = dataset_to_dense(ctx.load("align"))
keep = sorted({int(k) for k in keep_shapes.split(",") if k.strip()} | {model.n_components_})"""),
    code("""recon = reconstruction_dataset(model, dense, keep)
summary = recon[["error_mean", "error_max", "gsdf_error", "ostium_error"]].mean("sample").to_dataframe()
summary"""),
    md("## Write the entry"),
    code("""ctx.write({"data": recon}, samples=dense.sample_ids, failed={})
print(recon)"""),
    md("## Reconstruction with n modes, geometry and GSDF (the thesis's Figures 3.32 and 3.33)"),
    code(FIGS + """

_ = show_figures({"reconstruct": recon, "pca": model_ds}, ["fig3_32", "fig3_33"])"""),
])

write("10_generate.ipynb", [
    md("""# Stage 10 · generate

New shapes from mode weights in standard deviations (a warning past 3): by default each of the
first `modes` modes at each of `sd_values`. Each is written as a mesh (VTP) carrying its GSDF,
with the ostium contours (the GSDF zero level set) as polylines, and checked for plausibility
(no self-intersection, a positive radius everywhere)."""),
    params('modes: int = 3  # the first modes to walk along\n'
           'sd_values: str = "-2,-1,0,1,2"  # weights in standard deviations'),
    code(HEAD + """
from ssm_lib.pipeline.steps.generate import generated_dataset, generate_along_modes
from ssm_lib.shape.model import ShapeModel

ctx = StageContext("generate", registry_dir, output_dir, input_ids)
parameters = dict(modes=modes, sd_values=sd_values)
model_ds = ctx.load("pca")
model = ShapeModel.from_dataset(model_ds)
sds = [float(v) for v in sd_values.split(",") if v.strip()]"""),
    code("""shapes = generate_along_modes(model, model_ds, min(modes, model.n_components_), sds, ctx.out)
pd.DataFrame([{k: v for k, v in s.items() if k != "mesh"} for s in shapes]).set_index("name")"""),
    md("## Write the entry"),
    code("""ds = generated_dataset(shapes, parameters)
ctx.write({"data": ds}, samples=[s["name"] for s in shapes], failed={})
print(ds)"""),
])

write("11_figures.ipynb", [
    md("""# Stage 11 · figures

The thesis's figures regenerated from the registry entries of this run (never recomputed): each a
PNG for a paper and, where it helps, an interactive HTML, with an index page that says which
entries each came from. `ssm run` copies them to `reports/figures/`; `ssm figures` does the same
from the latest entries."""),
    params(""),
    code(HEAD + """
from ssm_lib.pipeline.figures import figures_from_entries

ctx = StageContext("figures", registry_dir, output_dir, input_ids)
parameters = {}"""),
    code("""records, index = figures_from_entries({s: ctx.entry(s) for s in
                                       ("parameterize", "branches", "scale", "gsdf", "remesh",
                                        "align", "pca", "reconstruct")}, ctx.out / "figures")
pd.DataFrame([{"id": r["id"], "title": r["title"], "files": " ".join(r["files"]),
               "skipped": r.get("skipped") or ""} for r in records]).set_index("id")"""),
    code("""for r in records:
    if not r.get("skipped"):
        display(Image(filename=str(ctx.out / "figures" / r["files"][0]), width=700))"""),
    code("""ctx.write({}, samples=[], failed={})"""),
])

write("12_explorer.ipynb", [
    md("""# Stage 12 · explorer

The interactive principal-component explorer as one HTML file with no server and no network
(`explorer.html`; `ssm run` copies it to `reports/explorer.html`): a slider per mode, the
surface coloured by GSDF with the ostium contours, presets, and a sample picker showing any
training sample and its reconstruction with n modes. `ssm explore` serves the same model in a
trame app."""),
    params('n_modes: int = 5  # modes with a slider'),
    code(HEAD + """
from ssm_lib.viz.explorer import write_explorer

ctx = StageContext("explorer", registry_dir, output_dir, input_ids)
parameters = dict(n_modes=n_modes)
model_ds = ctx.load("pca")
recon = ctx.load("reconstruct")
aligned = ctx.load("align")"""),
    code("""path = write_explorer(model_ds, ctx.out / "explorer.html", n_modes=n_modes,
                      reconstructions=recon, training=aligned)
print(f"{path.name}: {path.stat().st_size / 1e6:.1f} MB")"""),
    code("""ctx.write({}, samples=[str(s) for s in model_ds["sample"].values], failed={})"""),
])
