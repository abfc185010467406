"""The thesis's figures (stage 13) from registry datasets: PNG for a paper, HTML to explore.

Each ``fig_*`` function is pure: datasets in, a :class:`FigureOutput` out (a matplotlib Figure or an
RGB image array for the PNG, and optionally a plotly Figure for the HTML). :func:`write_figures` is
the edge that saves them and returns one record per figure; :func:`write_index` writes the page that
shows them with the registry entries each came from.

Inputs (xarray Datasets, keyed by stage name in ``write_figures``):

- ``cohort``, ``parent`` and ``holes``: ragged meshes of stages 00 and 01 (the opened inputs, the
  filled parents with ``patch``, the parents with holes with their ``loop_vertex`` loops);
  ``centerlines``: stage 01's parent centerlines with their landmarks (Figs. 3.1 to 3.3, 3.6
  to 3.8).
- ``parameterize`` / ``branches`` / ``scale`` / ``gsdf``: ragged per-sample meshes
  (:func:`ssm_lib.dataset.dataset_to_meshes`) with point fields ``xi``, ``eta`` (and ``patch``);
  ``gsdf`` adds ``gdf``, ``membership``, ``gsdf``; ostium loops
  (:func:`ssm_lib.dataset.dataset_to_ostium_loops`) in ``branches`` (or a later mesh stage).
- ``remesh`` / ``align``: dense ``shape(sample, vertex, feature)`` with ``xi``, ``eta`` coords,
  ``grid_faces`` and ``n_xi``, ``n_eta`` attrs (:func:`ssm_lib.dataset.dataset_to_dense`).
- ``pca``: the model (``mean``, ``components``, ``explained_variance``, ``scores``, ...); the
  thesis's figures see its parent grid's rows only, ``model`` (set from ``pca``) the whole
  model with its head vessels (the ``whole_modes`` figure).
- ``evaluation``: ``compactness``, ``generalization``, ``specificity`` over ``n_modes``;
  ``stability``: the ``pca`` entry's mode stability; ``correlation``: the ``metrics`` entry's
  metric-by-mode correlation.
- ``reconstruct``: ``error_mean``, ``error_max``, ``gsdf_error``, ``ostium_error`` over
  (sample, n_modes), optionally ``reconstruction(sample, n, vertex, feature)``.

3-D views are rendered off-screen with pyvista, with one camera per cohort (computed from the
bounds of every sample shown) so samples can be compared; 2-D plots use matplotlib's Agg canvas.
All lengths are mm.
"""

from __future__ import annotations

import html as _html
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ssm_lib.viz.fig_grid import fig_grid, fig_gsdf_contours_plane, fig_remeshed_rings
from ssm_lib.viz.fig_inputs import (
    fig_holes_and_filled,
    fig_inputs,
    fig_parent_centerlines,
    fig_parent_holes,
    fig_parents_over_inputs,
)
from ssm_lib.viz.fig_model import (
    correlation_heatmap,
    fig_evaluation,
    fig_mode_contours_plane,
    fig_mode_displacement,
    fig_mode_variation,
    fig_reconstruction_geometry,
    fig_reconstruction_gsdf,
    fig_scores_heatmap,
    fig_variance,
    fig_whole_modes,
    fig_whole_reconstructions,
    mode_camera,
    stability_figure,
)
from ssm_lib.viz.fig_samples import (
    fig_field_plane,
    fig_field_surface,
    fig_gdf_shifted_plane,
    fig_ostium_loops,
    fig_parametric_plane,
    fig_parametric_surface,
    fig_scaling,
)
from ssm_lib.viz.render import FigureOutput

__all__ = [
    "FIGURES",
    "FigureOutput",
    "FigureSpec",
    "fig_evaluation",
    "fig_field_plane",
    "fig_field_surface",
    "fig_grid",
    "fig_gsdf_contours_plane",
    "fig_mode_contours_plane",
    "fig_mode_displacement",
    "fig_mode_variation",
    "fig_ostium_loops",
    "fig_parametric_plane",
    "fig_parametric_surface",
    "fig_reconstruction_geometry",
    "fig_reconstruction_gsdf",
    "fig_remeshed_rings",
    "fig_scaling",
    "fig_scores_heatmap",
    "fig_variance",
    "write_figures",
    "write_index",
]


# --------------------------------------------------------------------------- the figure table
@dataclass(frozen=True)
class FigureSpec:
    """One figure: its id (thesis numbering), title, declared PNG size (w, h) px, the inputs it
    needs (each a tuple of alternative input names, the first present is used), the point fields
    or variables each used input must have, and the builder ``build(datasets, context)``."""

    id: str
    title: str
    size: tuple[int, int]
    needs: tuple[tuple[str, ...], ...]
    build: Callable[[list, dict], FigureOutput]
    requires: tuple[tuple[str, ...], ...] = ()
    optional: tuple[str, ...] = field(default=())


MESH_STAGES = ("parameterize", "branches", "scale", "gsdf")
LOOP_STAGES = ("branches", "scale", "gsdf")
DENSE_STAGES = ("remesh", "align")


def _mode_cam(ctx, model_ds):
    if "mode_camera" not in ctx:
        ctx["mode_camera"] = mode_camera(model_ds)
    return ctx["mode_camera"]


def _grid_from(ctx, model_ds):
    if "xi" in model_ds and "eta" in model_ds:
        return None
    for name in DENSE_STAGES:
        ds = ctx["inputs"].get(name)
        if ds is not None and "xi" in ds.coords and "eta" in ds.coords:
            return (ds["xi"].values, ds["eta"].values)
    raise KeyError("neither the model nor a remeshed dataset has xi/eta per vertex")


def _spec_list() -> list[FigureSpec]:
    S = FigureSpec

    def sample(c):
        return c.get("sample")

    specs = [
        S(
            "fig3_1",
            "The input meshes, opened (each along its arch's plane)",
            (1600, 900),
            (("cohort",),),
            lambda d, c: fig_inputs(d[0], size=(1600, 900)),
        ),
        S(
            "fig3_2",
            "The parents (gold) over the input meshes",
            (1600, 900),
            (("cohort",), ("parent",)),
            lambda d, c: fig_parents_over_inputs(d[0], d[1], size=(1600, 900)),
        ),
        S(
            "fig3_3",
            "Parent centerlines, with the landmarks of the anatomical cuts",
            (1600, 900),
            (("parent",), ("centerlines",)),
            lambda d, c: fig_parent_centerlines(d[0], d[1], size=(1600, 900)),
            ((), ("cl_points",)),
        ),
        S(
            "fig3_6",
            "The parents with holes, the hole boundaries highlighted (Figs. 3.6 and 3.7)",
            (1600, 900),
            (("holes",),),
            lambda d, c: fig_parent_holes(d[0], size=(1600, 900)),
            (("loop_vertex",),),
        ),
        S(
            "fig3_8",
            "The parents with holes (grey) against the filled parents (patches gold)",
            (1600, 900),
            (("holes",), ("parent",)),
            lambda d, c: fig_holes_and_filled(d[0], d[1], size=(1600, 900)),
        ),
        S(
            "fig3_4",
            "Parametric coordinates xi and eta on the surface",
            (1200, 1000),
            (MESH_STAGES,),
            lambda d, c: fig_parametric_surface(d[0], sample(c), (1200, 1000)),
            (("xi", "eta"),),
        ),
        S(
            "fig3_5",
            "The parent mesh in the (xi, eta) plane",
            (1400, 700),
            (MESH_STAGES,),
            lambda d, c: fig_parametric_plane(d[0], sample(c), (1400, 700)),
            (("xi", "eta"),),
        ),
        S(
            "fig3_9",
            "Ostium loops on the parent",
            (1600, 600),
            (LOOP_STAGES,),
            lambda d, c: fig_ostium_loops(d[0], size=(1600, 600)),
            (("loop_vertex",),),
        ),
        S(
            "fig3_10",
            "Scaling: centerline lengths before and after, centerlines overlaid",
            (1500, 600),
            (("branches", "parameterize"), ("scale",)),
            lambda d, c: fig_scaling(d[0], d[1], (1500, 600)),
            (("eta",), ("eta",)),
        ),
    ]
    for fid_s, fid_p, name, what in (
        ("fig3_14", "fig3_15", "gdf", "GDF"),
        ("fig3_17", "fig3_18", "membership", "Membership"),
        ("fig3_19", "fig3_20", "gsdf", "GSDF"),
    ):
        specs.append(
            S(
                fid_s,
                f"{what} on the surface",
                (1200, 600),
                (("gsdf",),),
                lambda d, c, n=name: fig_field_surface(d[0], n, sample(c), (1200, 600)),
                ((name,),),
            )
        )
        specs.append(
            S(
                fid_p,
                f"{what} in the (xi, eta) plane",
                (1400, 700),
                (("gsdf",),),
                lambda d, c, n=name: fig_field_plane(d[0], n, sample(c), (1400, 700)),
                ((name, "xi", "eta"),),
            )
        )
    specs += [
        S(
            "fig3_16",
            "The GDF in the (xi, eta) plane, shifted off the seam for each ostium",
            (1500, 500),
            (("gsdf",),),
            lambda d, c: fig_gdf_shifted_plane(d[0], sample(c), (1500, 500)),
            (("gdf", "xi", "eta", "loop_vertex"),),
        ),
        S(
            "fig3_21",
            "The remeshing grid",
            (1400, 650),
            (DENSE_STAGES,),
            lambda d, c: fig_grid(d[0], sample(c), (1400, 650)),
            (("shape", "grid_faces"),),
        ),
        S(
            "fig3_22",
            "Remeshed GSDF contours in the (xi, eta) plane",
            (1400, 650),
            (("remesh", "align"),),
            lambda d, c: fig_gsdf_contours_plane(d[0], sample(c), (1400, 650)),
            (("shape",),),
        ),
        S(
            "fig3_23",
            "Remeshed rings coloured by eta and xi",
            (1200, 650),
            (DENSE_STAGES,),
            lambda d, c: fig_remeshed_rings(d[0], sample(c), (1200, 650)),
            (("shape",),),
        ),
        S(
            "fig3_26",
            "Variance, explained variance ratio and cumulative against modes",
            (1400, 1000),
            (("pca",),),
            lambda d, c: fig_variance(d[0], (1400, 1000)),
            (("explained_variance", "explained_variance_ratio"),),
        ),
    ]
    for m, fid in ((1, "fig3_27"), (2, "fig3_28"), (3, "fig3_29")):
        specs.append(
            S(
                fid,
                f"Shape along PC{m} at -2, 0, +2 sd (black: GSDF = 0)",
                (1500, 600),
                (("pca",),),
                lambda d, c, m=m: fig_mode_variation(
                    d[0], m, camera=_mode_cam(c, d[0]), size=(1500, 600)
                ),
                (("mean", "components", "grid_faces"),),
            )
        )
    specs += [
        S(
            "whole_modes",
            "The whole aorta along PC 1 to 3 at -2, 0, +2 sd (beside Figs. 3.27 to 3.29)",
            (1500, 1500),
            (("model",),),
            lambda d, c: fig_whole_modes(d[0], size=(1500, 1500)),
            (("weight", "grid_faces"),),
        ),
        S(
            "whole_reconstructions",
            "Each training sample's whole aorta rebuilt from all modes (title: mean / 95th "
            "percentile distance to its input, mm)",
            (1600, 1600),
            (("model",), ("reconstruct",)),
            lambda d, c: fig_whole_reconstructions(
                d[0], d[1], c["inputs"].get("whole"), size=(1600, 1600)
            ),
            (("weight", "grid_faces", "scores"), ()),
            ("whole",),
        ),
        S(
            "fig3_30",
            "GSDF zero level set in (xi, eta) along PC 1 to 3",
            (1500, 550),
            (("pca",),),
            lambda d, c: fig_mode_contours_plane(d[0], grid=_grid_from(c, d[0]), size=(1500, 550)),
            (("mean", "components"),),
        ),
        S(
            "fig3_31",
            "Displacement along PC 1 to 3 at +2 sd on the mean shape",
            (1500, 600),
            (("pca",),),
            lambda d, c: fig_mode_displacement(d[0], camera=_mode_cam(c, d[0]), size=(1500, 600)),
            (("mean", "components", "grid_faces"),),
        ),
        S(
            "fig3_32",
            "Reconstruction with n modes: geometry",
            (1600, 1000),
            (("reconstruct",), ("pca",)),
            lambda d, c: fig_reconstruction_geometry(
                d[0], d[1], c["inputs"].get("align"), sample(c), (1600, 1000)
            ),
            (("error_mean", "error_max"), ("scores", "grid_faces")),
            ("align",),
        ),
        S(
            "fig3_33",
            "Reconstruction with n modes: GSDF",
            (1600, 1000),
            (("reconstruct",), ("pca",)),
            lambda d, c: fig_reconstruction_gsdf(
                d[0], d[1], c["inputs"].get("align"), sample(c), _grid_from(c, d[1]), (1600, 1000)
            ),
            (("gsdf_error", "ostium_error"), ("scores",)),
            ("align",),
        ),
        S(
            "fig3_34",
            "Scores of every sample on every mode (raw)",
            (1200, 900),
            (("pca",),),
            lambda d, c: fig_scores_heatmap(d[0], False, (1200, 900)),
            (("scores",),),
        ),
        S(
            "fig3_35",
            "Scores normalised by each mode's standard deviation",
            (1200, 900),
            (("pca",),),
            lambda d, c: fig_scores_heatmap(d[0], True, (1200, 900)),
            (("scores", "explained_variance"),),
        ),
        S(
            "stability",
            "Modes you can trust: bootstrap and leave-one-out angles, broken stick, parallel analysis",
            (1200, 400),
            (("stability",),),
            lambda d, c: FigureOutput(stability_figure(d[0]), None),
            (("bootstrap_angle_median",),),
        ),
        S(
            "metrics_modes",
            "Morphometrics against the modes' scores (Pearson r)",
            (900, 900),
            (("correlation",),),
            lambda d, c: FigureOutput(correlation_heatmap(d[0]), None),
            (("r",),),
        ),
        S(
            "evaluation",
            "Compactness, generalization and specificity",
            (1500, 500),
            (("evaluation", "pca"),),
            lambda d, c: fig_evaluation(d[0], (1500, 500)),
            (("compactness",),),
        ),
    ]
    return specs


#: every figure write_figures makes, in order
FIGURES: tuple[FigureSpec, ...] = tuple(_spec_list())


def _has(ds: xr.Dataset, names: Sequence[str]) -> bool:
    return all(n in ds.variables or n in ds.coords for n in names)


def _resolve(spec: FigureSpec, inputs: Mapping[str, Any]):
    """(names used, datasets) or (None, reason)."""
    used, dss = [], []
    for k, alts in enumerate(spec.needs):
        req = spec.requires[k] if k < len(spec.requires) else ()
        found = [a for a in alts if inputs.get(a) is not None]
        ok = [a for a in found if _has(inputs[a], req)]
        if not ok:
            if found:
                return None, (
                    f"input {found[0]!r} has no {', '.join(req)} "
                    f"(needs one of {', '.join(alts)} with them)"
                )
            return None, f"no {' or '.join(repr(a) for a in alts)} input"
        used.append(ok[0])
        dss.append(inputs[ok[0]])
    return used, dss


def _save_png(obj, path: Path) -> tuple[int, int]:
    if isinstance(obj, np.ndarray):
        from PIL import Image

        Image.fromarray(np.ascontiguousarray(obj, dtype=np.uint8)).save(path)
        return obj.shape[1], obj.shape[0]
    # drawn at 100 dpi on white and saved as RGB: matplotlib's own PNG carries an alpha
    # channel that is opaque everywhere, 6 % of the demo's figures' bytes
    from PIL import Image

    obj.set_dpi(100)
    obj.patch.set_facecolor("white")
    obj.canvas.draw()
    rgb = np.asarray(obj.canvas.buffer_rgba())[..., :3]
    Image.fromarray(np.ascontiguousarray(rgb)).save(path)
    return rgb.shape[1], rgb.shape[0]


def write_figures(
    inputs: Mapping[str, xr.Dataset | None],
    out_dir: str | os.PathLike,
    entry_ids: Mapping[str, str] | None = None,
    *,
    figures: Sequence[str] | None = None,
    html: bool = True,
    sample: str | None = None,
) -> list[dict]:
    """Make every figure that the inputs allow; write ``<id>.png`` (+ ``<id>.html``) in out_dir.

    Parameters
    ----------
    inputs : dict of input name -> xarray.Dataset or None
        Names as in the module docstring (stage names, plus ``evaluation``). A missing (or None)
        input skips the figures that need it, with a note in the record.
    out_dir : path
        Created if needed; the HTML figures share one ``plotly.min.js`` there.
    entry_ids : dict of input name -> registry entry id, optional
        Recorded in each record (and shown by :func:`write_index`).
    figures : sequence of figure ids, optional
        Only these (default: all of :data:`FIGURES`).
    html : bool
        Also write the interactive plotly HTML where the figure has one.
    sample : str, optional
        The sample shown by single-sample figures (default: each dataset's first).

    Returns
    -------
    list of dict
        One per figure: ``id``, ``title``, ``files`` (names relative to out_dir), ``size``
        [w, h] px declared, ``inputs`` (names used), ``entries`` {name: id}, ``skipped`` (the
        reason, or "" when it was made).
    """
    from ssm_lib.io.dataset import parent_rows

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ids = dict(entry_ids or {})
    inputs = dict(inputs)
    if inputs.get("pca") is not None:  # the thesis's figures draw the parent grid's rows
        inputs.setdefault("model", inputs["pca"])  # the whole model: its vessels too
        inputs["pca"] = parent_rows(inputs["pca"])
    ctx: dict[str, Any] = {"inputs": inputs, "sample": sample}
    records, pending = [], []
    wanted = set(figures) if figures is not None else None
    for spec in FIGURES:
        if wanted is not None and spec.id not in wanted:
            continue
        rec = {
            "id": spec.id,
            "title": spec.title,
            "files": [],
            "size": list(spec.size),
            "inputs": [],
            "entries": {},
            "skipped": "",
        }
        used, dss = _resolve(spec, inputs)
        if used is None:
            rec["skipped"] = dss
            records.append(rec)
            continue
        used += [o for o in spec.optional if inputs.get(o) is not None]
        rec["inputs"] = used
        rec["entries"] = {u: ids[u] for u in used if u in ids}
        try:
            res = spec.build(dss, ctx)
        except (KeyError, ValueError) as e:
            rec["skipped"] = f"could not be made: {e}"
            records.append(rec)
            continue
        png = out / f"{spec.id}.png"
        w, h = _save_png(res.png, png)
        if [w, h] != rec["size"]:
            rec["size_written"] = [w, h]
        rec["files"].append(png.name)
        if html and res.html is not None:
            pending.append((rec, res.html))
        records.append(rec)
    _write_html(out, pending)
    return records


#: the fields of a surface trace that figures of one sample's mesh share: its points, and its
#: triangles (the same through stages 02 to 06, which move the points or add fields)
_GEOMETRY = ("x", "y", "z", "i", "j", "k")


def _digest(value) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:12]


def _surface_key(data: list) -> str | None:
    """A digest of the triangles of the surface a figure draws first (a Mesh3d's i, j, k), or
    None when its first trace is not a surface."""
    first = data[0] if data else {}
    if first.get("type") != "mesh3d" or not all(f in first for f in _GEOMETRY):
        return None
    return _digest([first[f] for f in ("i", "j", "k")])


def _write_html(out: Path, pending: Sequence[tuple[dict, Any]]) -> None:
    """Write each figure's interactive page ``<id>.html`` (plotly, with the ``plotly.min.js``
    beside it) and add it to its record's files. Figures that draw surfaces of the same
    triangles (Figs. 3.4, 3.9, 3.14, 3.17 and 3.19 draw one sample's parent, as parameterised,
    scaled and with its GSDF, each in its own field) share one page, ``surfaces-<digest>.html``,
    which carries each of their arrays of points and triangles once, with a menu of those
    figures; each figure's own page then opens that one at it (``#<id>``). On the 24-aorta
    demo each of those five pages was 1.45 to 1.49 MB, 1.24 MB of it points and triangles, of
    which the five held two sets of points and one of triangles."""
    import json

    import plotly.io as pio

    groups: dict[str, list] = {}
    for rec, fig in pending:
        spec = json.loads(pio.to_json(fig, validate=False))
        groups.setdefault(_surface_key(spec["data"]) or f"id:{rec['id']}", []).append(
            (rec, fig, spec)
        )
    for key, members in groups.items():
        if len(members) < 2 or key.startswith("id:"):
            for rec, fig, _ in members:
                hp = out / f"{rec['id']}.html"
                # a fixed div id (plotly's default is a random uuid): the same figure, the
                # same bytes
                fig.write_html(
                    str(hp), include_plotlyjs="directory", full_html=True, div_id=rec["id"]
                )
                rec["files"].append(hp.name)
            continue
        page = f"surfaces-{key}.html"
        pool, figs, order = {}, {}, []
        for rec, _, spec in members:
            data = spec["data"]
            first = dict(data[0])
            for f in _GEOMETRY:  # each array once, in the pool, named by its digest
                name = _digest(first[f])
                pool.setdefault(name, first[f])
                first[f] = {"pool": name}
            data[0] = first
            figs[rec["id"]] = {"title": rec["title"], "data": data, "layout": spec["layout"]}
            order.append(rec["id"])
        payload = json.dumps({"pool": pool, "figures": figs, "order": order})
        text = _SURFACES_PAGE.replace("%%DATA%%", payload.replace("</", "<\\/"))
        (out / page).write_text(text, encoding="utf-8")
        for rec, _, _ in members:
            target = _html.escape(f"{page}#{rec['id']}", quote=True)
            (out / f"{rec['id']}.html").write_text(
                _STUB_PAGE.replace("%%TARGET%%", target)
                .replace("%%ID%%", _html.escape(rec["id"]))
                .replace("%%TITLE%%", _html.escape(rec["title"])),
                encoding="utf-8",
            )
            rec["files"].append(f"{rec['id']}.html")
            rec["shared_html"] = page
    if any("shared_html" in rec for rec, _ in pending) and not (out / "plotly.min.js").exists():
        from plotly.offline import get_plotlyjs

        (out / "plotly.min.js").write_text(get_plotlyjs(), encoding="utf-8")


#: the page of figures that share a surface (:func:`_write_html`): the surfaces' arrays once,
#: each figure's traces (naming its arrays) and layout, a menu, and the figure named by the
#: URL's #fragment
_SURFACES_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>figures</title>
<script src="plotly.min.js"></script>
<style>body{margin:0;font-family:sans-serif} #bar{padding:6px 10px;height:28px}
#plot{width:100vw;height:calc(100vh - 40px)}</style></head>
<body><div id="bar"><label>figure <select id="pick"></select></label></div>
<div id="plot"></div>
<script type="application/json" id="figures">%%DATA%%</script>
<script>
(function () {
  "use strict";
  var P = JSON.parse(document.getElementById("figures").textContent);
  var pick = document.getElementById("pick");
  P.order.forEach(function (id) {
    var o = document.createElement("option");
    o.value = id;
    o.textContent = id + ": " + P.figures[id].title;
    pick.appendChild(o);
  });
  function show(id) {
    if (!Object.prototype.hasOwnProperty.call(P.figures, id)) id = P.order[0];
    var f = P.figures[id];
    var data = f.data.map(function (t, n) {
      if (n) return t;
      var u = Object.assign({}, t);  // the surface: its arrays from the pool
      Object.keys(u).forEach(function (k) { if (u[k] && u[k].pool) u[k] = P.pool[u[k].pool]; });
      return u;
    });
    Plotly.react("plot", data, f.layout, {responsive: true});
    pick.value = id;
    document.title = id;
    window.ssmShown = id;
  }
  pick.addEventListener("change", function () { location.hash = pick.value; });
  window.addEventListener("hashchange", function () { show(location.hash.slice(1)); });
  show(location.hash.slice(1));
})();
</script></body></html>
"""

#: a figure's own page when it shares a surface page: it opens that page at the figure
_STUB_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>%%ID%%</title>
<meta http-equiv="refresh" content="0; url=%%TARGET%%"></head>
<body><a href="%%TARGET%%">%%ID%%: %%TITLE%%</a></body></html>
"""


def write_index(
    records: Sequence[Mapping[str, Any]],
    out_dir: str | os.PathLike,
    title: str = "Aorta SSM: figures",
) -> Path:
    """Write ``index.html`` in out_dir: every figure (image + link to its HTML) with the registry
    entries it came from, and the figures that were skipped with the reason."""
    e = _html.escape
    made = [r for r in records if not r.get("skipped")]
    skipped = [r for r in records if r.get("skipped")]
    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{e(title)}</title>",
        (
            "<style>body{font-family:sans-serif;margin:2em;max-width:1700px}"
            "figure{margin:2em 0;border-top:1px solid #ccc;padding-top:1em}"
            "img{max-width:100%;border:1px solid #eee}.src{color:#555;font-size:90%}"
            "</style></head><body>"
        ),
        f"<h1>{e(title)}</h1>",
        f"<p>{len(made)} figures made, {len(skipped)} skipped.</p>",
    ]
    if skipped:
        parts.append("<h2>Skipped</h2><ul id='skipped'>")
        parts += [
            f"<li><b>{e(r['id'])}</b> {e(r['title'])}: {e(r['skipped'])}</li>" for r in skipped
        ]
        parts.append("</ul>")
    for r in made:
        src = ", ".join(
            f"{e(k)} <code>{e(str(r['entries'].get(k, 'no entry id')))}</code>" for k in r["inputs"]
        )
        parts.append(f"<figure id='{e(r['id'])}'><h2>{e(r['id'])}: {e(r['title'])}</h2>")
        for f in r["files"]:
            if f.endswith(".png"):
                parts.append(
                    f"<a href='{e(f)}'><img src='{e(f)}' alt='{e(r['title'])}' "
                    f"width='{r['size'][0]}'></a>"
                )
            else:
                parts.append(f"<p><a href='{e(f)}'>interactive version ({e(f)})</a></p>")
        parts.append(
            f"<figcaption class='src'>{r['size'][0]} x {r['size'][1]} px; from: "
            f"{src}</figcaption></figure>"
        )
    parts.append("</body></html>")
    path = Path(out_dir) / "index.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def show_figures(
    inputs: Mapping,
    figure_ids: Sequence[str],
    folder: str | Path,
    show: Callable[[object], None] | None = None,
) -> list[dict]:
    """Write the figures ``figure_ids`` that ``inputs`` (``{input name: Dataset}``, as
    :func:`ssm_lib.viz.figures.write_figures` takes them) allow into ``folder`` (PNG only),
    print each one's id and title and display it; a figure that cannot be made prints why.
    Returns the records of :func:`~ssm_lib.viz.figures.write_figures`."""
    from ssm_lib.viz.notebook import show_image

    folder = Path(folder)
    records = write_figures(inputs, folder, figures=list(figure_ids), html=False)
    for r in records:
        if r.get("skipped"):
            print(r["id"], "skipped:", r["skipped"])
        else:
            print(r["id"], r["title"])
            show_image(folder / r["files"][0], **({} if show is None else {"show": show}))
    return records
