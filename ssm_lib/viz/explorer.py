"""The standalone PC explorer (stage 14): one self-contained HTML file (plotly.js inlined, no
server, works from file://) with a slider per mode, presets and a sample picker.

Also the model convention shared by the figures and the trame app (until ``ssm_lib.shape.model`` is
unified with it): a shape is ``(mean * w + sum_k scores[k] * components[k]) / w`` per feature
(``w`` = ``feature_weight``), and a weight of ``c`` standard deviations on mode k is the score
``c * sqrt(explained_variance[k])``. Shapes are arrays of shape (n_vertex, 4): x, y, z, gsdf in mm.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ssm_lib.shape import FEATURES

__all__ = [
    "FEATURES",
    "explorer_data",
    "explorer_html",
    "gsdf_limit",
    "model_arrays",
    "model_shape",
    "whole_colours",
    "write_explorer",
]


#: the whole-aorta figures' and the trame app's colours (matplotlib names): the parent, then
#: each vessel slot's (a slot not listed gets OTHER_VESSEL_COLOUR)
PARENT_COLOUR = "lightgray"
VESSEL_COLOURS = {"BCA": "tab:red", "LCCA": "tab:green", "LSA": "tab:blue"}
OTHER_VESSEL_COLOUR = "tab:orange"


def whole_colours(slots: Sequence[str]) -> list[str]:
    """The colour of each label of a whole surface: 0 the parent, 1 + j the j-th slot's."""
    return [PARENT_COLOUR] + [VESSEL_COLOURS.get(str(s), OTHER_VESSEL_COLOUR) for s in slots]


def model_arrays(model_ds: xr.Dataset, modes: int | None = None) -> dict[str, Any]:
    """The model's arrays with features in the order x, y, z, gsdf.

    Returns a dict: ``mean`` (n_vertex, 4) mm, ``components`` (n_mode, n_vertex, 4) (weighted
    feature space, unit norm; of the first ``modes`` modes only when given: a figure draws a
    few modes of a model of N - 1, and the components are the model's one array the size of
    the cohort), ``variance`` (n_mode,) mm^2, ``ratio`` (n_mode,), ``weight``
    (4,), ``scores`` (n_sample, n_mode), ``samples`` list of ids, ``modes`` (n_mode,) labels,
    ``faces`` (n_face, 3) int, ``features`` the tuple x, y, z, gsdf.
    """
    from ssm_lib.io.dataset import parent_rows

    for v in ("mean", "components", "explained_variance", "grid_faces"):
        if v not in model_ds:
            raise KeyError(f"the model dataset has no {v!r} variable")
    model_ds = parent_rows(model_ds)  # the surface: the parent grid's rows
    feats = [str(f) for f in model_ds["feature"].values]
    missing = [f for f in FEATURES if f not in feats]
    if missing:
        raise KeyError(f"the model has no feature(s) {missing} (it has {feats})")
    order = [feats.index(f) for f in FEATURES]
    mean = model_ds["mean"].transpose("vertex", "feature").values[:, order].astype(float)
    comp = model_ds["components"].transpose("mode", "vertex", "feature")
    if modes is not None:
        comp = comp.isel(mode=slice(0, int(modes)))
    comp = np.asarray(comp.values, dtype=float)  # a view where it can be: no copy
    if order != list(range(len(order))):
        comp = comp[:, :, order]
    var = np.asarray(model_ds["explained_variance"].values, float)
    if "feature_weight" in model_ds:
        w = np.asarray(model_ds["feature_weight"].values, float)[order]
    else:
        w = np.array([1.0, 1.0, 1.0, float(model_ds.attrs.get("gsdf_weight", 1.0))])
    ratio = (
        np.asarray(model_ds["explained_variance_ratio"].values, float)
        if "explained_variance_ratio" in model_ds
        else var / var.sum()
    )
    if "scores" in model_ds:
        scores = model_ds["scores"].transpose("sample", "mode").values.astype(float)
        samples = [str(s) for s in model_ds["sample"].values]
    else:
        scores, samples = np.zeros((0, len(var))), []
    stab = (
        np.asarray(model_ds["loo_angle_median"].values, float)
        if "loo_angle_median" in model_ds
        else np.full(len(var), np.nan)
    )
    return {
        "mean": mean,
        "components": comp,
        "variance": var,
        "ratio": ratio,
        "stability": stab,
        "weight": w,
        "scores": scores,
        "samples": samples,
        "modes": [int(m) for m in model_ds["mode"].values],
        "faces": model_ds["grid_faces"].values.astype(np.int64),
        "features": FEATURES,
    }


def mode_note(arrays: dict, i: int) -> str:
    """What the explorers say of mode ``i`` beside its name: its share of the variance and,
    when measured, its stability ("41.1 %, LOO 8 deg": the median leave-one-out angle to the
    full-data mode; large angles mean a mode of these particular samples)."""
    text = f"{100 * arrays['ratio'][i]:.1f} %"
    angle = arrays["stability"][i] if i < len(arrays["stability"]) else np.nan
    return text + (f", LOO {angle:.0f} deg" if np.isfinite(angle) else "")


def _arch_camera(points: np.ndarray) -> dict:
    """A plotly scene camera along the normal of the arch's plane
    (:func:`ssm_lib.viz.render.arch_view`), the ascending aorta on the left."""
    from ssm_lib.viz.render import arch_view

    n, up = arch_view(points)
    eye = 1.9 * np.asarray(n)
    return {
        "eye": dict(zip("xyz", map(float, eye), strict=True)),
        "up": dict(zip("xyz", map(float, up), strict=True)),
    }


def preset_metrics(model_ds: xr.Dataset, arrays: dict, n_sliders: int) -> dict[str, str]:
    """The morphometrics of the mean and of each mode at -2 and +2 sd against the mean's
    (:func:`ssm_lib.shape.metrics.metrics_text`), keyed "mean" and "k:sd" (k from 0)."""
    from ssm_lib.io.dataset import parent_rows
    from ssm_lib.shape.metrics import metrics_text, shape_metrics

    p = parent_rows(model_ds)
    if "xi" not in p.coords or "eta" not in p.coords:
        return {}
    xi, eta = p["xi"].values, p["eta"].values
    mean = shape_metrics(arrays["mean"], xi, eta, arrays["faces"])
    out = {"mean": metrics_text(mean, mean)}
    for k in range(n_sliders):
        for sd in (-2, 2):
            w = np.zeros(k + 1)
            w[k] = sd
            m = shape_metrics(model_shape(arrays, w), xi, eta, arrays["faces"])
            out[f"{k}:{sd}"] = metrics_text(m, mean)
    return out


def vessel_arrays(model_ds: xr.Dataset) -> dict[str, Any] | None:
    """The head-vessel rows of a whole-aorta model (None for a parent-only model): ``slots``,
    ``k`` points each, ``mean`` (n_slot * k, 4) of x, y, z, radius (mm), ``components``
    (n_mode, n_slot * k, 4) and ``weight`` (n_slot * k, 4), the rows in slot order."""
    if "row_block" not in model_ds.coords or "weight" not in model_ds:
        return None
    block = np.asarray(model_ds["row_block"].values).astype(str)
    rows = np.flatnonzero(block != "parent")
    if not len(rows):
        return None
    slots = list(dict.fromkeys(block[rows]))
    k = int(len(rows) // len(slots))
    pick = model_ds.isel(vertex=rows)
    return {
        "slots": slots,
        "k": k,
        "mean": pick["mean"].transpose("vertex", "feature").values.astype(float),
        "components": pick["components"].transpose("mode", "vertex", "feature").values,
        "weight": pick["weight"].transpose("vertex", "feature").values.astype(float),
    }


def model_shape(
    model_ds: xr.Dataset | dict,
    weights: Sequence[float] | None = None,
    *,
    scores: Sequence[float] | None = None,
) -> np.ndarray:
    """A shape of the model, ndarray of shape (n_vertex, 4): x, y, z, gsdf in mm.

    Parameters
    ----------
    model_ds : xarray.Dataset (the stage-08 model) or the dict of :func:`model_arrays`
    weights : sequence of float, optional
        Standard deviations for the first ``len(weights)`` modes (score = w * sqrt(variance)).
    scores : sequence of float, optional
        Raw scores for the first ``len(scores)`` modes instead (e.g. a training sample's).
    """
    picked = scores if scores is not None else weights
    given = np.asarray(() if picked is None else picked, float)
    a = model_ds if isinstance(model_ds, dict) else model_arrays(model_ds, modes=len(given))
    k = len(a["variance"])
    if len(given) > k:
        raise ValueError(
            f"{len(given)} {'weights' if scores is None else 'scores'} for a model of {k} modes"
        )
    if len(given) > len(a["components"]):
        raise ValueError(
            f"{len(given)} modes asked of arrays holding the first {len(a['components'])} "
            "modes' components (model_arrays(..., modes=))"
        )
    sc = (
        given
        if scores is not None
        else given * np.sqrt(np.maximum(a["variance"][: len(given)], 0.0))
    )
    wt = a["weight"]
    return (a["mean"] * wt + np.tensordot(sc, a["components"][: len(sc)], axes=1)) / wt


def gsdf_limit(values) -> float:
    """Colour limit (mm) for a GSDF: three times the deepest inside value, so the ostia and their
    neighbourhood use the colour range (far values saturate), within [5 mm, 99th pct of |g|]."""
    g = np.asarray(values, float)
    g = g[np.isfinite(g)]
    if not g.size:
        return 1.0
    top = max(float(np.percentile(np.abs(g), 99)), 1e-6)
    return float(min(top, max(3.0 * max(-g.min(), 0.0), 5.0)))


def _flat(arr: np.ndarray, decimals: int) -> list:
    return np.round(np.asarray(arr, np.float64).ravel(), decimals).tolist()


def _packed(values, decimals: int = 3, base=None) -> dict[str, Any]:
    """A float array as the page carries it. Its values are rounded to ``decimals`` (mm), so
    where they (less ``base``, the mean a training shape is carried against) are within
    +-32,767 steps of ``10**-decimals``, they travel as ``{"i2": base64 of little-endian int16
    step counts, "step": 10**-decimals}`` (and ``"base": "mean"`` when against the mean),
    exactly and in 8/3 characters a value; else as ``{"f4": base64 of little-endian
    float32}``, 16/3 characters a value (float32 keeps the 3 decimals: its spacing is 1.5e-5
    mm at 200 mm), where a JSON number of 3 decimals takes about 7.5. The 24-aorta demo's page
    (its 24 training shapes, the mean and ten modes, each mode and shape in int16): 15.6 MB as
    JSON numbers, 13.2 MB all float32, 9.6 MB so, 4.8 MB of which is plotly.js."""
    import base64

    v = np.asarray(values, dtype=np.float64).ravel()
    if base is not None:
        v = v - np.asarray(base, dtype=np.float64).ravel()
    steps = np.round(v * 10.0**decimals)
    if len(steps) and np.abs(steps).max() <= np.iinfo(np.int16).max:
        out = {
            "i2": base64.b64encode(steps.astype("<i2").tobytes()).decode("ascii"),
            "step": 10.0**-decimals,
        }
        return out if base is None else dict(out, base="mean")
    a = np.ascontiguousarray(values, dtype="<f4")
    return {"f4": base64.b64encode(a.tobytes()).decode("ascii")}


def _packed_indices(values) -> dict[str, str]:
    """Vertex indices as the page carries them: ``{"u2": base64 of little-endian uint16}``
    when they fit (a grid of up to 65,536 vertices), else ``{"i4": ...}`` of int32: 8/3 or
    16/3 characters an index, where a JSON number of the demo's grid takes about 5.9."""
    import base64

    a = np.asarray(values).ravel()
    kind = "u2" if not len(a) or (a.min() >= 0 and a.max() < 2**16) else "i4"
    raw = np.ascontiguousarray(a, dtype="<u2" if kind == "u2" else "<i4").tobytes()
    return {kind: base64.b64encode(raw).decode("ascii")}


def _packed_data(data: dict[str, Any], decimals: int = 3) -> dict[str, Any]:
    """:func:`explorer_data` (its values rounded to ``decimals``) with its shapes and modes
    :func:`_packed`, each training shape against the mean (the page's script unpacks them once,
    as it starts)."""

    def pack(v, base=None):
        return _packed(v, decimals, base)

    out = dict(data, mean=pack(data["mean"]), basis=[pack(b) for b in data["basis"]])
    out["faces"] = _packed_indices(data["faces"])
    if data["training"] is not None:
        out["training"] = {s: pack(v, data["mean"]) for s, v in data["training"].items()}
    if data["vessels"] is not None:
        v = data["vessels"]
        out["vessels"] = dict(v, mean=pack(v["mean"]), basis=[pack(b) for b in v["basis"]])
    return out


def _bounds(shapes: Sequence[np.ndarray], pad: float = 0.05) -> list[list[float]]:
    pts = np.concatenate([s[:, :3] for s in shapes])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = (hi - lo).max() / 2 * (1 + pad)
    c = (lo + hi) / 2
    return [[float(c[i] - half), float(c[i] + half)] for i in range(3)]


def explorer_data(
    model_ds: xr.Dataset,
    n_modes: int = 5,
    reconstructions: xr.Dataset | None = None,
    training: xr.Dataset | None = None,
    max_reconstruction_modes: int = 10,
    decimals: int = 3,
) -> dict[str, Any]:
    """The JSON embedded in the page (pure).

    ``basis[k]`` is mode k at one standard deviation in mm, ``sqrt(var_k) components_k / w``,
    flattened as (n_vertex, 4), so the page computes ``mean + sum_k c_k basis[k]`` for weights
    ``c`` in sd; ``scores_sd`` are the training samples' scores in sd (reconstruction with n
    modes: the first n of them). ``training``: a dense dataset (stage 08) whose shapes are
    embedded as well; ``reconstructions``: a stage-09 dataset whose errors the page shows.
    """
    from ssm_lib.io.dataset import dataset_to_dense

    a = model_arrays(model_ds)
    k = len(a["variance"])
    n_sliders = max(0, min(int(n_modes), k))
    n_basis = min(k, max(n_sliders, int(max_reconstruction_modes)))
    sd = np.sqrt(np.maximum(a["variance"], 0.0))
    basis = [sd[i] * a["components"][i] / a["weight"] for i in range(n_basis)]
    scores_sd = np.divide(
        a["scores"][:, :n_basis],
        sd[:n_basis],
        out=np.zeros_like(a["scores"][:, :n_basis]),
        where=sd[:n_basis] > 0,
    )
    extremes = [a["mean"]] + [a["mean"] + s * b for b in basis[:n_sliders] for s in (-3, 3)]
    va = vessel_arrays(model_ds)
    vessels = None
    if va is not None:
        vb = [sd[i] * va["components"][i] / va["weight"] for i in range(n_basis)]
        vessels = {
            "slots": va["slots"],
            "k": va["k"],
            "mean": _flat(va["mean"], decimals),
            "basis": [_flat(b, decimals) for b in vb],
        }
        extremes += [va["mean"]] + [va["mean"] + s * b for b in vb[:n_sliders] for s in (-3, 3)]
    data: dict[str, Any] = {
        "n_vertex": int(a["mean"].shape[0]),
        "mean": _flat(a["mean"], decimals),
        "basis": [_flat(b, decimals) for b in basis],
        "faces": a["faces"].ravel().tolist(),
        "modes": [
            {"label": f"PC{m}", "ratio": round(float(r), 6), "note": mode_note(a, i)}
            for i, (m, r) in enumerate(zip(a["modes"][:n_basis], a["ratio"][:n_basis]))
        ],
        "metrics": preset_metrics(model_ds, a, n_sliders),
        "n_sliders": n_sliders,
        "samples": a["samples"],
        "scores_sd": np.round(scores_sd, 5).tolist(),
        "gsdf_limit": gsdf_limit(a["mean"][:, 3]),
        "training": None,
        "errors": None,
        "vessels": vessels,
    }
    if training is not None:
        d = dataset_to_dense(training)
        if d.shape.shape[1] != data["n_vertex"]:
            raise ValueError(
                f"the training shapes have {d.shape.shape[1]} vertices, the model "
                f"{data['n_vertex']}: they are not on the same grid"
            )
        order = [d.features.index(f) for f in FEATURES]
        shapes = {s: d.shape[i][:, order] for i, s in enumerate(d.sample_ids)}
        data["training"] = {s: _flat(v, decimals) for s, v in shapes.items()}
        extremes += list(shapes.values())
    if reconstructions is not None:
        errs = {}
        ids = [str(s) for s in reconstructions["sample"].values]
        for name in ("error_mean", "error_max", "gsdf_error", "ostium_error"):
            if name in reconstructions:
                e = reconstructions[name].transpose("sample", "n_modes").values
                # JSON has no inf (an ostium lost or invented) nor NaN: they become null
                errs[name] = {
                    s: [float(v) if np.isfinite(v) else None for v in np.round(e[i], 4)]
                    for i, s in enumerate(ids)
                }
        data["errors"] = {
            "n_modes": [int(n) for n in reconstructions["n_modes"].values],
            "values": errs,
        }
    data["ranges"] = _bounds(extremes)
    return data


_CSS = """
body { font-family: sans-serif; margin: 0; display: flex; height: 100vh; }
#ssm-controls { width: 300px; padding: 10px; overflow-y: auto; border-right: 1px solid #ddd;
  font-size: 13px; }
#ssm-controls h3 { margin: 10px 0 4px; font-size: 14px; }
.ssm-row { display: flex; align-items: center; gap: 6px; margin: 3px 0; }
.ssm-row label { width: 110px; }
.ssm-row input[type=range] { flex: 1; }
.ssm-val { width: 42px; text-align: right; font-variant-numeric: tabular-nums; }
#ssm-presets button { margin: 2px; font-size: 12px; }
#ssm-status { margin-top: 10px; padding: 6px; background: #f4f4f4; font-size: 12px; }
#ssm-main { flex: 1; min-width: 0; }
"""

# The page's script: it computes shape = mean + sum_k w_k basis_k, the GSDF zero level set by
# marching triangles over the grid faces, and restyles the plotly traces (0: the surface,
# 1: the contour, 2...: the head vessels of a whole-aorta model, one per slot).
_JS = r"""
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("ssm-data").textContent);
  // the shapes and modes come as {"f4": base64 of little-endian float32} or {"i2": base64 of
  // little-endian int16 step counts, "step": mm, "base": "mean" when against the mean} (_packed)
  function unpack(o) {
    var b = atob(o.f4 || o.i2), bytes = new DataView(new ArrayBuffer(b.length));
    for (var i = 0; i < b.length; i++) bytes.setUint8(i, b.charCodeAt(i));
    var out, j;
    if (o.f4) {
      out = new Float32Array(b.length / 4);
      for (j = 0; j < out.length; j++) out[j] = bytes.getFloat32(4 * j, true);
      return out;
    }
    var base = o.base === "mean" ? D.mean : null;
    out = new Float32Array(b.length / 2);
    for (j = 0; j < out.length; j++) {
      out[j] = bytes.getInt16(2 * j, true) * o.step + (base ? base[j] : 0);
    }
    return out;
  }
  // the faces' vertex indices come as {"u2": ...} or {"i4": ...} (_packed_indices)
  function unpackIndices(o) {
    var b = atob(o.u2 || o.i4), bytes = new DataView(new ArrayBuffer(b.length));
    for (var i = 0; i < b.length; i++) bytes.setUint8(i, b.charCodeAt(i));
    var wide = !o.u2, out = wide ? new Int32Array(b.length / 4) : new Uint16Array(b.length / 2);
    for (var j = 0; j < out.length; j++) {
      out[j] = wide ? bytes.getInt32(4 * j, true) : bytes.getUint16(2 * j, true);
    }
    return out;
  }
  D.faces = unpackIndices(D.faces);
  D.mean = unpack(D.mean);
  D.basis = D.basis.map(unpack);
  if (D.training) Object.keys(D.training).forEach(function (s) {
    D.training[s] = unpack(D.training[s]);
  });
  if (D.vessels) {
    D.vessels.mean = unpack(D.vessels.mean);
    D.vessels.basis = D.vessels.basis.map(unpack);
  }
  var gd = document.getElementById("ssm-plot");
  var V = D.n_vertex, K = D.basis.length;
  var weights = new Array(K).fill(0);
  window.ssmRenderCount = 0;

  function shapeFromWeights(w) {
    var s = Float64Array.from(D.mean);
    for (var k = 0; k < w.length; k++) {
      if (!w[k]) continue;
      var b = D.basis[k];
      for (var i = 0; i < s.length; i++) s[i] += w[k] * b[i];
    }
    return s;
  }

  // GSDF = 0 on each triangle: the segment between the two edges whose ends change sign.
  function zeroContour(s) {
    var x = [], y = [], z = [], f = D.faces;
    for (var t = 0; t < f.length; t += 3) {
      var hits = [];
      for (var e = 0; e < 3; e++) {
        var a = f[t + e], b = f[t + (e + 1) % 3];
        var ga = s[4 * a + 3], gb = s[4 * b + 3];
        if ((ga < 0) !== (gb < 0)) {
          var u = ga / (ga - gb);
          hits.push([s[4 * a] + u * (s[4 * b] - s[4 * a]),
                     s[4 * a + 1] + u * (s[4 * b + 1] - s[4 * a + 1]),
                     s[4 * a + 2] + u * (s[4 * b + 2] - s[4 * a + 2])]);
        }
      }
      if (hits.length === 2) {
        x.push(hits[0][0], hits[1][0], null);
        y.push(hits[0][1], hits[1][1], null);
        z.push(hits[0][2], hits[1][2], null);
      }
    }
    return {x: x, y: y, z: z, segments: x.length / 3};
  }

  // The head vessels (a whole-aorta model): mean + sum_k w_k basis_k over their rows, each
  // slot one polyline of k points (x, y, z; the radius sets the line's width once).
  function vesselsFromWeights(w) {
    var Vd = D.vessels, v = Float64Array.from(Vd.mean);
    for (var k = 0; k < w.length && k < Vd.basis.length; k++) {
      if (!w[k]) continue;
      var b = Vd.basis[k];
      for (var i = 0; i < v.length; i++) v[i] += w[k] * b[i];
    }
    return v;
  }

  function drawVessels(w) {
    if (!D.vessels) return Promise.resolve();
    var v = vesselsFromWeights(w), n = D.vessels.k, xs = [], ys = [], zs = [], idx = [];
    D.vessels.slots.forEach(function (slot, j) {
      var x = [], y = [], z = [];
      for (var p = 0; p < n; p++) {
        var r = 4 * (j * n + p);
        x.push(v[r]); y.push(v[r + 1]); z.push(v[r + 2]);
      }
      xs.push(x); ys.push(y); zs.push(z); idx.push(2 + j);
    });
    window.ssmVessels = v;
    return Plotly.restyle(gd, {x: xs, y: ys, z: zs}, idx);
  }

  function draw(s, text, w) {
    var x = new Array(V), y = new Array(V), z = new Array(V), g = new Array(V);
    for (var i = 0; i < V; i++) {
      x[i] = s[4 * i]; y[i] = s[4 * i + 1]; z[i] = s[4 * i + 2]; g[i] = s[4 * i + 3];
    }
    var c = zeroContour(s);
    window.ssmShape = s;  // what is drawn, for tests and the console
    window.ssmContour = c;
    document.getElementById("ssm-status").textContent =
      text + " | ostium contour: " + c.segments + " segments";
    return Plotly.restyle(gd, {x: [x], y: [y], z: [z], intensity: [g]}, [0])
      .then(function () { return Plotly.restyle(gd, {x: [c.x], y: [c.y], z: [c.z]}, [1]); })
      .then(function () { return drawVessels(w || []); })
      .then(function () { window.ssmRenderCount += 1; });
  }

  function fmt(v) { return (v >= 0 ? "+" : "") + v.toFixed(2); }

  function showModel() {
    var parts = [];
    for (var k = 0; k < D.n_sliders; k++) {
      if (weights[k]) parts.push(D.modes[k].label + " " + fmt(weights[k]) + " sd");
    }
    return draw(shapeFromWeights(weights), parts.length ? parts.join(", ") : "mean shape", weights);
  }

  function setSliders(w) {
    for (var k = 0; k < D.n_sliders; k++) {
      var v = Math.max(-3, Math.min(3, w[k] || 0));
      document.getElementById("ssm-w" + k).value = v;
      document.getElementById("ssm-v" + k).textContent = fmt(v);
    }
  }

  function showSample() {
    var sid = document.getElementById("ssm-sample").value;
    if (!sid) return showModel();
    var i = D.samples.indexOf(sid);
    var n = parseInt(document.getElementById("ssm-n").value, 10);
    var what = document.getElementById("ssm-what").value;
    if (what === "training" && D.training && D.training[sid]) {
      // its vessels: the reconstruction from every embedded mode
      return draw(Float64Array.from(D.training[sid]), "sample " + sid + ": training shape",
                  D.scores_sd[i]);
    }
    var w = D.scores_sd[i].slice(0, n);
    setSliders(w);
    var text = "sample " + sid + ": reconstruction with " + n + " modes";
    if (D.errors) {
      var j = D.errors.n_modes.indexOf(n), ev = D.errors.values;
      if (j >= 0 && ev.error_mean && ev.error_mean[sid]) {
        text += " (mean error " + ev.error_mean[sid][j].toFixed(2) + " mm";
        if (ev.error_max) text += ", max " + ev.error_max[sid][j].toFixed(2) + " mm";
        text += ")";
      }
    }
    return draw(shapeFromWeights(w), text, w);
  }

  function toModel() {
    document.getElementById("ssm-sample").value = "";
    for (var k = 0; k < K; k++) weights[k] = 0;
    for (k = 0; k < D.n_sliders; k++) {
      weights[k] = parseFloat(document.getElementById("ssm-w" + k).value);
      document.getElementById("ssm-v" + k).textContent = fmt(weights[k]);
    }
    return showModel();
  }

  function build() {
    var box = document.getElementById("ssm-sliders");
    for (var k = 0; k < D.n_sliders; k++) {
      var row = document.createElement("div");
      row.className = "ssm-row";
      row.innerHTML = "<label for='ssm-w" + k + "'>" + D.modes[k].label + " (" +
        D.modes[k].note + ")</label>" +
        "<input type='range' id='ssm-w" + k + "' min='-3' max='3' step='0.1' value='0'>" +
        "<span class='ssm-val' id='ssm-v" + k + "'>+0.00</span>";
      box.appendChild(row);
      row.querySelector("input").addEventListener("input", toModel);
    }
    var pre = document.getElementById("ssm-presets");
    var met = document.getElementById("ssm-metrics");
    function preset(label, k, v) {
      var btn = document.createElement("button");
      btn.textContent = label;
      btn.addEventListener("click", function () {
        var w = new Array(D.n_sliders).fill(0);
        if (k >= 0) w[k] = v;
        setSliders(w);
        toModel();
        var text = D.metrics[k >= 0 ? k + ":" + v : "mean"];
        met.textContent = text ? label + ": " + text : "";
      });
      pre.appendChild(btn);
    }
    document.getElementById("ssm-sliders").addEventListener("input", function () {
      met.textContent = "";
    });
    preset("mean", -1, 0);
    for (k = 0; k < D.n_sliders; k++) {
      preset(D.modes[k].label + " -2 sd", k, -2);
      preset(D.modes[k].label + " +2 sd", k, 2);
    }
    var sel = document.getElementById("ssm-sample");
    D.samples.forEach(function (s) {
      var o = document.createElement("option"); o.value = s; o.textContent = s; sel.appendChild(o);
    });
    var ns = document.getElementById("ssm-n");
    for (var n = 1; n <= K; n++) {
      var o = document.createElement("option"); o.value = n; o.textContent = n + " modes";
      ns.appendChild(o);
    }
    ns.value = K;
    var what = document.getElementById("ssm-what");
    if (!D.training) what.querySelector("option[value=training]").disabled = true;
    [sel, ns, what].forEach(function (el) { el.addEventListener("change", showSample); });
  }

  function start() {
    if (!gd || !gd._fullLayout || !gd._fullLayout.scene) { setTimeout(start, 20); return; }
    build();
    showModel().then(function () { window.ssmReady = true; });
  }
  start();
})();
"""

_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>%%TITLE%%</title><style>%%CSS%%</style></head>
<body>
<div id="ssm-controls">
  <h2 style="font-size:16px;margin:4px 0">%%TITLE%%</h2>
  <h3>Modes (standard deviations)</h3><div id="ssm-sliders"></div>
  <h3>Presets</h3><div id="ssm-presets"></div>
  <div id="ssm-metrics" style="font-size:12px;margin:4px 0"></div>
  <h3>Training sample</h3>
  <div class="ssm-row"><label for="ssm-sample">sample</label>
    <select id="ssm-sample"><option value="">(none: the sliders)</option></select></div>
  <div class="ssm-row"><label for="ssm-what">show</label>
    <select id="ssm-what"><option value="reconstruction">reconstruction</option>
    <option value="training">training shape</option></select></div>
  <div class="ssm-row"><label for="ssm-n">with</label><select id="ssm-n"></select></div>
  <div id="ssm-status">loading</div>
  <p style="color:#666">Colour: GSDF (mm, negative inside an ostium); black: GSDF = 0; lines: the head vessels (a whole-aorta model).</p>
</div>
<div id="ssm-main">%%PLOT%%</div>
<script id="ssm-data" type="application/json">%%DATA%%</script>
<script>%%JS%%</script>
</body></html>
"""


def explorer_html(
    model_ds: xr.Dataset,
    n_modes: int = 5,
    reconstructions: xr.Dataset | None = None,
    training: xr.Dataset | None = None,
    title: str = "Aorta SSM explorer",
    **data_kw,
) -> str:
    """The explorer page as a string (pure): see :func:`write_explorer`."""
    import plotly.graph_objects as go

    data = explorer_data(model_ds, n_modes, reconstructions, training, **data_kw)
    mean = np.asarray(data["mean"], dtype=np.float32).reshape(-1, 4)  # as the page has it
    f = np.asarray(data["faces"]).reshape(-1, 3)
    f = f.astype(np.uint16 if len(mean) <= 2**16 else np.int32)  # plotly embeds its dtype
    lim = data["gsdf_limit"]
    fig = go.Figure(
        [
            go.Mesh3d(
                x=mean[:, 0],
                y=mean[:, 1],
                z=mean[:, 2],
                i=f[:, 0],
                j=f[:, 1],
                k=f[:, 2],
                intensity=mean[:, 3],
                colorscale="RdBu",
                cmin=-lim,
                cmax=lim,
                colorbar={"title": {"text": "GSDF (mm)"}},
                name="shape",
                lighting={"ambient": 0.5, "diffuse": 0.8, "specular": 0.2},
            ),
            go.Scatter3d(
                x=[],
                y=[],
                z=[],
                mode="lines",
                line={"color": "black", "width": 6},
                name="GSDF = 0",
                connectgaps=False,
            ),
        ]
    )
    colours = {"BCA": "#d62728", "LCCA": "#2ca02c", "LSA": "#1f77b4"}
    if data["vessels"] is not None:
        vm = np.asarray(data["vessels"]["mean"]).reshape(-1, data["vessels"]["k"], 4)
        for slot, pts in zip(data["vessels"]["slots"], vm, strict=True):
            fig.add_trace(
                go.Scatter3d(
                    x=pts[:, 0],
                    y=pts[:, 1],
                    z=pts[:, 2],
                    mode="lines",
                    line={
                        "color": colours.get(slot, "#ff7f0e"),
                        "width": 4 * float(pts[:, 3].mean()),
                    },
                    name=slot,
                )
            )
    r = data["ranges"]
    axis = {"visible": False}
    fig.update_layout(
        margin={"l": 0, "r": 0, "t": 0, "b": 0},
        showlegend=False,
        uirevision="keep",
        scene={
            "xaxis": dict(axis, range=r[0]),
            "yaxis": dict(axis, range=r[1]),
            "zaxis": dict(axis, range=r[2]),
            "aspectmode": "cube",
            "camera": _arch_camera(np.asarray(data["mean"], float).reshape(-1, 4)[:, :3]),
        },
    )
    plot = fig.to_html(
        full_html=False,
        include_plotlyjs=True,
        div_id="ssm-plot",
        default_height="100vh",
        config={"displaylogo": False},
    )
    packed = _packed_data(data, data_kw.get("decimals", 3))
    text = json.dumps(packed, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    esc = title.replace("&", "&amp;").replace("<", "&lt;")
    return (
        _PAGE.replace("%%CSS%%", _CSS)
        .replace("%%TITLE%%", esc)
        .replace("%%DATA%%", text)
        .replace("%%JS%%", _JS)
        .replace("%%PLOT%%", plot)
    )


def write_explorer(
    model_ds: xr.Dataset,
    path: str | os.PathLike,
    n_modes: int = 5,
    reconstructions: xr.Dataset | None = None,
    training: xr.Dataset | None = None,
    **kw,
) -> Path:
    """Write the standalone explorer: one HTML file with plotly.js and the data inlined.

    Parameters
    ----------
    model_ds : xarray.Dataset
        The stage-08 model (``mean``, ``components``, ``explained_variance``, ``scores``,
        ``feature_weight``, ``grid_faces``).
    path : path
        The HTML file to write.
    n_modes : int
        How many modes get a slider (-3 to +3 sd) and presets (+-2 sd).
    reconstructions : xarray.Dataset, optional
        Stage 11: its ``error_mean``/``error_max`` are shown for the picked sample and n.
    training : xarray.Dataset, optional
        Stage 08 dense shapes: the picker can then show each training shape itself (embedded:
        n_sample x n_vertex x 4 numbers).
    **kw
        ``max_reconstruction_modes`` (default 10: the modes embedded, so the largest n of a
        reconstruction), ``decimals`` (default 3: rounding in mm), ``title``.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(
        explorer_html(model_ds, n_modes, reconstructions, training, **kw), encoding="utf-8"
    )
    return p
