"""Stage 09, pca: the shape model (:mod:`ssm_lib.shape.model`) and its evaluation (:mod:`ssm_lib.shape.evaluation`), as tables and datasets."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import xarray as xr
from sklearn.utils.validation import check_is_fitted

from ssm_lib.shape.evaluation import compactness, generalization, specificity
from ssm_lib.shape.model import ShapeModel


class Shapes(NamedTuple):
    """What stage 09 models: ``X`` (n, rows, 4), the parent grid's rows then, when the head
    vessels are in the model, ``k`` points per slot of ``slots`` (x, y, z, radius); the
    ``sample_ids`` of its rows; the aligned samples left out and why (``dropped``)."""

    X: np.ndarray
    sample_ids: list[str]
    n_parent: int
    slots: list[str]
    k: int
    dropped: dict[str, str]

    @property
    def vessel_points(self) -> int:
        return len(self.slots) * self.k


VESSEL_MODES = ("all", "none")


def model_shapes(
    dense, vessels=None, mode: str = "all", slots: Sequence[str] | None = None
) -> Shapes:
    """Stage 09's shapes from the aligned cohort (``dense``: :class:`ssm_lib.io.dataset.Dense`)
    and its aligned head vessels (stage 08's ``vessels``). ``mode`` "none": the parent grid
    alone (the thesis's model). "all": each slot every kept sample has (or ``slots``, a model's
    own) appended as ``k`` rows of x, y, z, radius; an aligned sample without vessels (stage 05
    refused it) is left out, with its reason in ``dropped``."""
    if mode not in VESSEL_MODES:
        raise ValueError(f"[pca] vessels={mode!r}: use one of {', '.join(VESSEL_MODES)}")
    n_parent = dense.shape.shape[1]
    if mode == "none" or vessels is None:
        return Shapes(np.asarray(dense.shape), list(dense.sample_ids), n_parent, [], 0, {})
    have = [str(s) for s in vessels["sample"].values]
    keep = [s for s in dense.sample_ids if s in have]
    dropped = {
        s: f"{s}: no head vessels (stage 05 refused it); left out of the whole-aorta model"
        for s in dense.sample_ids
        if s not in have
    }
    v = vessels.sel(sample=keep)
    present = v["present"].values.astype(bool).all(axis=0)
    names = [str(b) for b in v["branch"].values]
    if slots is None:
        slots = [b for b, ok in zip(names, present, strict=True) if ok]
    k = int(v.sizes["point"])
    rows = [
        np.concatenate(
            [
                v["points"].sel(branch=b).transpose("sample", "point", "xyz").values,
                v["radius"].sel(branch=b).transpose("sample", "point").values[..., None],
            ],
            axis=-1,
        )
        for b in slots
    ]
    # One array for the cohort, each sample's grid rows read into it alone (from the file, for
    # a lazily opened cohort), the vessels' rows after them: the cohort is held once.
    X = np.empty((len(keep), n_parent + k * len(rows), dense.shape.shape[2]))
    at = {s: i for i, s in enumerate(dense.sample_ids)}
    for j, s in enumerate(keep):
        X[j, :n_parent] = np.asarray(dense.shape[at[s]])
    for b, r in enumerate(rows):
        X[:, n_parent + b * k : n_parent + (b + 1) * k] = r
    return Shapes(X, keep, n_parent, list(slots), k, dropped)


def fit_shape_model(
    shapes,
    gsdf_weight: float = 1.0,
    n_components: int = 0,
    svd_solver: str = "auto",
    seed: int = 0,
    vessel_weight: float = 1.0,
    radius_weight: float = 1.0,
) -> ShapeModel:
    """Stage 09's model of ``shapes`` (:class:`Shapes`, or a
    :class:`ssm_lib.io.dataset.Dense` for the parent alone), with the stage's parameters
    (``n_components`` 0: all modes). Fewer than 2 samples is an error that says so."""
    if not isinstance(shapes, Shapes):
        shapes = model_shapes(shapes, mode="none")
    if len(shapes.sample_ids) < 2:
        raise ValueError(
            f"[pca] a shape model needs at least 2 samples; this cohort has "
            f"{len(shapes.sample_ids)} after the earlier stages"
        )
    return ShapeModel(
        n_components=n_components or None,
        gsdf_weight=gsdf_weight,
        svd_solver=svd_solver,
        random_state=seed,
        vessel_points=shapes.vessel_points,
        vessel_weight=vessel_weight,
        radius_weight=radius_weight,
        copy=False,  # the cohort's matrix is the SVD's workspace, then holds the shapes again
    ).fit(shapes.X)


def as_float32(shapes: Shapes) -> Shapes:
    """``shapes`` with X as float32, for the evaluation after the fit: the registry stores the
    aligned shapes' large arrays to float32's precision
    (:data:`ssm_lib.pipeline.parts.ROUNDED_BITS`), so this changes none of the values it
    rounded (past the fit's own rounding, 1e-13 mm; a small cohort's vessel radii, stored
    exactly, by at most 2**-24 of their size, in the evaluation only) and halves the memory
    the cohort takes; the evaluation works on it by float64 blocks."""
    return shapes._replace(X=shapes.X.astype(np.float32))


def model_evaluation(
    model: ShapeModel,
    X,
    n_samples: int = 200,
    random_state=0,
    max_modes: int | None = None,
    left_out=None,
    candidates: int = 0,
    loo=None,
) -> xr.Dataset:
    """:func:`evaluation_dataset` (up to ``max_modes``, leaving out ``left_out``), or, with
    fewer than 3 shapes (leave-one-out needs a model of at least 2 others), an empty dataset
    whose ``note`` attribute says so."""
    if len(X) < 3:
        return xr.Dataset(attrs={"note": "fewer than 3 samples: no leave-one-out evaluation"})
    ds = evaluation_dataset(
        model,
        X,
        max_modes=max_modes or None,
        n_samples=n_samples,
        random_state=random_state,
        generalization_samples=left_out,
        specificity_candidates=candidates,
        loo=loo,
    )
    ds.attrs["generalization_left_out"] = len(X) if left_out is None else len(left_out)
    return ds


def model_dataset(model: ShapeModel, dense, aligned_attrs, parameters, shapes=None) -> xr.Dataset:
    """The model as stage 09's ``data`` (:meth:`ShapeModel.to_dataset`) with the grid of the
    aligned cohort (``dense`` and its attrs ``n_xi``, ``n_eta``) and the parameters. With head
    vessels (``shapes``: :class:`Shapes`), the vessel rows follow the grid's: ``xi``/``eta`` are
    NaN there, the coordinates ``row_block(vertex)`` ("parent" or the slot) and
    ``row_point(vertex)`` (the point along the vessel, -1 on the grid) say which row is which,
    and attrs ``vessel_slots`` (JSON) and ``vessel_k`` how to build a shape's rows again."""
    shapes = shapes if shapes is not None else model_shapes(dense, mode="none")
    pad = np.full(shapes.vessel_points, np.nan)

    def padded(name):
        c = dense.coords.get(name)
        return None if c is None else np.concatenate([np.asarray(c, float), pad])

    ds = model.to_dataset(
        shapes.sample_ids,
        xi=padded("xi"),
        eta=padded("eta"),
        grid_faces=dense.grid_faces,
        attrs={
            "n_xi": aligned_attrs["n_xi"],
            "n_eta": aligned_attrs["n_eta"],
            "parameters": dict(parameters),
            "vessel_slots": list(shapes.slots),
            "vessel_k": int(shapes.k),
        },
    )
    block = ["parent"] * shapes.n_parent + [b for b in shapes.slots for _ in range(shapes.k)]
    point = [-1] * shapes.n_parent + [j for _ in shapes.slots for j in range(shapes.k)]
    return ds.assign_coords(
        row_block=("vertex", np.array(block, dtype=object)),
        row_point=("vertex", np.array(point, dtype=np.int64)),
    )


def shapes_of_model(model_ds: xr.Dataset, dense, vessels=None) -> Shapes:
    """The shapes a stage 09 model was fitted on, built again from the aligned cohort and its
    aligned vessels: the model's own slots (none for a parent-only model)."""
    import json

    slots = json.loads(model_ds.attrs.get("vessel_slots", "[]"))
    if not slots:
        return model_shapes(dense, mode="none")
    if vessels is None:
        raise ValueError("[pca] the model has head vessels: give the aligned vessels")
    return model_shapes(dense, vessels, "all", slots=slots)


def evaluation_dataset(
    model: ShapeModel,
    X,
    max_modes: int | None = None,
    n_samples: int = 200,
    random_state=0,
    generalization_samples: Sequence[int] | None = None,
    specificity_candidates: int = 0,
    loo=None,
) -> xr.Dataset:
    """The three ShapeWorks curves on a common ``n_modes`` = 1..M axis, as a Dataset.

    Parameters
    ----------
    model : fitted ShapeModel
        Its parameters are also used for the leave-one-out fits.
    X : ndarray of shape (n_samples, n_vertices, 4)
        The training shapes (aligned, mm).
    max_modes : int, optional
        M, default (and at most) ``min(n_components_, n_samples - 2)``.
    n_samples, random_state :
        Random shapes per mode count for :func:`specificity`, and their seed.
    generalization_samples : sequence of int, optional
        Shapes left out in :func:`generalization` (default all).
    specificity_candidates : int
        :func:`specificity`'s ``candidates`` (default 0: the exact nearest shape).
    loo : LooErrors, optional
        :func:`~ssm_lib.shape.evaluation.loo_errors` of these shapes, if already computed.

    Returns
    -------
    xarray.Dataset
        over ``n_modes``: ``compactness`` (cumulative explained variance ratio),
        ``generalization`` and ``generalization_std`` (mm), ``specificity`` and
        ``specificity_std`` (mm).
    """
    check_is_fitted(model, "components_")
    m = min(model.n_components_, len(X) - 2)
    m = m if max_modes is None else min(int(max_modes), m)
    if m < 1:
        raise ValueError(f"the evaluation needs at least 3 shapes and 1 mode (M = {m})")
    gen = generalization(X, m, model=model, samples=generalization_samples, loo=loo)
    spec = specificity(
        model,
        X,
        range(1, m + 1),
        n_samples=n_samples,
        random_state=random_state,
        candidates=specificity_candidates,
    )
    ds = xr.Dataset(
        {
            "compactness": (
                "n_modes",
                compactness(model)[:m],
                {"long_name": "cumulative explained variance ratio", "units": "1"},
            ),
            "generalization": (
                "n_modes",
                gen.mean,
                {
                    "long_name": "leave-one-out reconstruction error (mean point distance)",
                    "units": "mm",
                },
            ),
            "generalization_std": ("n_modes", gen.std, {"units": "mm"}),
            "specificity": (
                "n_modes",
                spec.mean,
                {
                    "long_name": "random shapes' mean point distance to the nearest training shape",
                    "units": "mm",
                },
            ),
            "specificity_std": ("n_modes", spec.std, {"units": "mm"}),
        },
        coords={"n_modes": ("n_modes", np.arange(1, m + 1), {"long_name": "number of modes"})},
    )
    ds.attrs["specificity_samples"] = int(n_samples)
    ds.attrs["specificity_candidates"] = int(specificity_candidates)
    return ds


def variance_table(model: ShapeModel):
    """Per mode: variance (mm^2), explained variance ratio and its cumulative sum (%), the
    thesis's Figure 3.26 as numbers."""
    import pandas as pd

    ratio = 100.0 * np.asarray(model.explained_variance_ratio_)
    return pd.DataFrame(
        {
            "variance_mm2": np.asarray(model.explained_variance_),
            "explained_%": ratio,
            "cumulative_%": np.cumsum(ratio),
        },
        index=pd.Index(np.arange(1, len(ratio) + 1), name="mode"),
    )


def known_factors(entry, sample_ids: Sequence[str], step: int = 32) -> dict[str, dict]:
    """Each sample's known factors (its synthetic ground truth's ``factors``), read from the
    cohort ``entry``'s ``truth`` ``step`` samples at a time: a sample's truth is a JSON text
    of about 50,000 characters (195 kB as numpy's fixed-width unicode), so the whole cohort's
    at once would take 0.4 MB per aorta. A sample without one (a real mesh) is left out."""
    import json

    from ssm_lib.pipeline.registry import NoSamplesDatasetError

    ids = [str(s) for s in sample_ids]
    out = {}
    for i in range(0, len(ids), step):
        try:
            ds = entry.open_dataset("truth", samples=ids[i : i + step])
        except NoSamplesDatasetError:
            continue  # none of these samples has a ground truth
        for s, j in zip(ds["sample"].values, ds["ground_truth"].values, strict=True):
            out[str(s)] = json.loads(str(j))["factors"]
    return out


def factor_correlations(
    model: ShapeModel, sample_ids: Sequence[str], factors: Mapping[str, Mapping], n_modes: int = 5
):
    """Pearson r between each known factor of the synthetic cohort (``factors``: {sample: {factor:
    value}}, :func:`known_factors`) and the scores of the first ``n_modes`` modes; the column
    ``best`` is the largest |r|."""
    import pandas as pd

    ids = [s for s in sample_ids if s in factors]
    rows = [i for i, s in enumerate(sample_ids) if s in factors]
    scores = np.asarray(model.scores_)[rows, :n_modes]
    out = {}
    for f in sorted(factors[ids[0]]):
        v = np.array([factors[s][f] for s in ids], float)
        out[f] = [
            float(np.corrcoef(v, scores[:, k])[0, 1]) if np.std(v) > 0 else np.nan
            for k in range(scores.shape[1])
        ]
    table = pd.DataFrame(out, index=[f"PC{k + 1}" for k in range(scores.shape[1])]).T
    table["best"] = table.abs().max(axis=1)
    return table
