"""Stage 10, metrics: each sample's morphometrics (:mod:`ssm_lib.geometry.morphometrics`) in its
own mm, and their correlation with the model's modes, as the stage's datasets."""

from __future__ import annotations

import numpy as np
import xarray as xr

from ssm_lib.geometry.morphometrics import METRICS, UNITS, morphometrics

#: published ranges the cohort's values are checked against: (low, high, source)
LITERATURE = {
    "bca_lcca_spacing_mm": (6.0, 18.0, "12 +- 6 mm along the centerline, as quoted in issue 15"),
    "lcca_lsa_spacing_mm": (13.0, 25.0, "19 +- 6 mm along the centerline, as quoted in issue 15"),
    "bca_lcca_distance_mm": (6.0, 18.0, "12 +- 6 mm, as quoted in issue 15"),
    "lcca_lsa_distance_mm": (13.0, 25.0, "19 +- 6 mm, as quoted in issue 15"),
    "descending_tortuosity": (1.05, 1.15, "descending thoracic aorta, as quoted in issue 15"),
}


def _lcca_diameters(vessels: xr.Dataset | None, scale: xr.Dataset) -> dict[str, float]:
    """Each sample's LCCA diameter in its own mm: twice the median radius of stage 05's vessel
    beyond its first 5 points (the ostium's flare), undone from the scaled frame."""
    if vessels is None or "LCCA" not in [str(b) for b in vessels["branch"].values]:
        return {}
    factor = dict(zip(map(str, scale["sample"].values), scale["scale_factor"].values.tolist()))
    out = {}
    for s in map(str, vessels["sample"].values):
        v = vessels.sel(sample=s, branch="LCCA")
        if bool(v["present"]) and s in factor:
            out[s] = float(2.0 * np.median(v["radius"].values[5:]) / factor[s])
    return out


def sample_metrics(parent_cls, loops_ds, parents_ds, ends_ds, scale_ds, vessels=None) -> dict:
    """``{sample: {metric: value}}`` from stage 01's ``centerlines``, ``loops`` and ``data``,
    stage 00's ``ends`` (the superior direction), stage 04's ``data`` (the scale factors) and
    stage 05's vessels (LCCA diameter, takeoff angles; optional)."""
    from ssm_lib.io.dataset import dataset_to_centerlines, dataset_to_meshes
    from ssm_lib.pipeline.steps.branches import loops_by_sample

    cls = dataset_to_centerlines(parent_cls)
    loops = loops_by_sample(loops_ds, list(cls))
    walls = dataset_to_meshes(parents_ds)
    up = dict(zip(map(str, ends_ds["main_sample"].values), ends_ds["superior"].values))
    lcca = _lcca_diameters(vessels, scale_ds)
    takeoff: dict[str, dict] = {}
    if vessels is not None:
        for s in map(str, vessels["sample"].values):
            v = vessels.sel(sample=s)
            takeoff[s] = {
                str(b): float(a)
                for b, a, ok in zip(
                    v["branch"].values, v["takeoff_angle"].values, v["present"].values
                )
                if ok
            }
    return {
        s: morphometrics(
            cl,
            [(lp.branch, lp.points) for lp in loops[s]],
            up.get(s, np.array([0.0, 0.0, 1.0])),
            np.asarray(walls[s].points) if s in walls else None,
            lcca.get(s, np.nan),
            takeoff.get(s),
        )
        for s, cl in cls.items()
        if loops[s]
    }


def metrics_dataset(values: dict, parameters: dict) -> xr.Dataset:
    """``value(sample, metric)`` with each metric's unit (coordinate ``unit``)."""
    from ssm_lib.io.dataset import set_provenance

    samples = list(values)
    ds = xr.Dataset(
        {
            "value": (
                ("sample", "metric"),
                np.array([[values[s][m] for m in METRICS] for s in samples], float).reshape(
                    -1, len(METRICS)
                ),
                {"long_name": "morphometric value (see ssm_lib.geometry.morphometrics)"},
            )
        },
        coords={
            "sample": np.array(samples, dtype=object),
            "metric": list(METRICS),
            "unit": ("metric", [UNITS[m] for m in METRICS]),
        },
        attrs={"title": "morphometrics of each sample, in its own mm (stage 10)"},
    )
    set_provenance(ds, "parameters", parameters)
    return ds


def ranges_table(ds: xr.Dataset):
    """Per metric: the cohort's min, median, max and count, and the published range it is
    checked against (with the share of samples inside it), as a DataFrame."""
    import pandas as pd

    rows = []
    for m in map(str, ds["metric"].values):
        v = ds["value"].sel(metric=m).values
        v = v[np.isfinite(v)]
        lit = LITERATURE.get(m)
        row = {
            "metric": m,
            "unit": str(ds["unit"].sel(metric=m).values),
            "n": len(v),
            "min": v.min() if len(v) else np.nan,
            "median": np.median(v) if len(v) else np.nan,
            "max": v.max() if len(v) else np.nan,
            "published": f"{lit[0]:g} to {lit[1]:g} ({lit[2]})" if lit else "",
            "inside %": 100.0 * np.mean((v >= lit[0]) & (v <= lit[1]))
            if lit and len(v)
            else np.nan,
        }
        rows.append(row)
    return pd.DataFrame(rows).set_index("metric")


def mode_correlations(ds: xr.Dataset, model_ds: xr.Dataset, n_modes: int = 5) -> xr.Dataset:
    """Pearson r of each metric with each of the first ``n_modes`` PC scores, over the model's
    samples that have the metric (``r(metric, mode)``, ``n(metric)``); NaN for a metric that is
    constant or has fewer than 3 samples."""
    ids = [str(s) for s in model_ds["sample"].values]
    have = [s for s in ids if s in set(map(str, ds["sample"].values))]
    k = min(int(n_modes), int(model_ds.sizes["mode"]))
    scores = model_ds["scores"].sel(sample=have).values[:, :k]
    values = ds["value"].sel(sample=have).values
    r = np.full((values.shape[1], k), np.nan)
    n = np.zeros(values.shape[1], np.int64)
    for i in range(values.shape[1]):
        ok = np.isfinite(values[:, i])
        n[i] = ok.sum()
        if n[i] >= 3 and np.std(values[ok, i]) > 0:
            for j in range(k):
                r[i, j] = np.corrcoef(values[ok, i], scores[ok, j])[0, 1]
    return xr.Dataset(
        {
            "r": (("metric", "mode"), r, {"long_name": "Pearson correlation with the PC score"}),
            "n": ("metric", n, {"long_name": "samples with the metric"}),
        },
        coords={"metric": ds["metric"].values, "mode": np.arange(1, k + 1)},
        attrs={"title": "correlation of each metric with each mode's scores (stage 10)"},
    )
