"""Which modes can be trusted: their stability under resampling, and how many rise above noise.

- **Stability** (bootstrap and leave-one-out): the model is fitted again on resampled cohorts;
  each of its modes is matched to a full-data mode (up to sign and order: the assignment that
  maximises the summed |cosine|, :func:`match_modes`) and the angle between them is recorded. A
  mode whose angle stays small is a direction of the data, not of the particular samples; two
  modes of nearly equal variance swap and mix, and both show large angles.
- **How many modes** (:func:`broken_stick`, :func:`parallel_analysis`): a mode is worth
  interpreting when it explains more variance than the broken-stick expectation (Jackson 1993)
  or more than the same mode of cohorts whose features were permuted between samples
  independently (Horn's parallel analysis, the 95th percentile).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from sklearn.utils import check_random_state

from ssm_lib.shape.model import WeightedRows, block_step


class Stability(NamedTuple):
    """``bootstrap`` (B, k) and ``loo`` (n, k): angles (degrees) of each full-data mode to its
    match in each refit; ``broken_stick`` (k,) the expected variance ratios; ``parallel`` (k,)
    the permuted cohorts' 95th percentile of each mode's variance ratio; ``n_broken_stick`` and
    ``n_parallel``: the leading modes above each."""

    bootstrap: np.ndarray
    loo: np.ndarray
    broken_stick: np.ndarray
    parallel: np.ndarray
    n_broken_stick: int
    n_parallel: int


def _directions(model, k: int) -> np.ndarray:
    c = np.asarray(model.components_, float).reshape(model.n_components_, -1)[:k]
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def _pca_rows(
    flat: WeightedRows, idx: np.ndarray, k: int, gram: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` principal directions (unit rows) and all variance ratios of the rows
    ``idx`` of the weighted shapes ``flat`` (rows may repeat: a bootstrap resample), the
    model's own fit on its weighted features, from ``gram`` = ``A A^T``, computed once for
    every refit: the resample's centred Gram is H G[idx, idx] H, and its directions B^T u_j
    come from one (d, n) x (n, k) product, so a refit costs m^2 + n d k, not m^2 d (a second
    at n = 384, d = 40,000)."""
    idx = np.asarray(idx)
    g = gram[np.ix_(idx, idx)]
    r = g.mean(axis=0)
    var, u = np.linalg.eigh(g - r[:, None] - r[None, :] + r.mean())
    order = np.argsort(var)[::-1]
    var, u = var[order], u[:, order]
    keep = var > 1e-10 * max(var[0], 1e-300)
    var, u = var[keep], u[:, keep]
    uk = u[:, :k]
    n = flat.shape[0]
    coef = np.zeros((n, uk.shape[1]))
    np.add.at(coef, idx, uk)  # sum of the rows' weights, a repeated row counted each time
    counts = np.bincount(idx, minlength=n).astype(float)
    mean = flat.t_dot(counts) / len(idx)
    v = (flat.t_dot(coef) - np.outer(mean, uk.sum(axis=0))).T
    return v / np.linalg.norm(v, axis=1, keepdims=True), var / var.sum()


def _weighted(model, X) -> WeightedRows:
    """The model's weighted shapes A = X * weight as :class:`WeightedRows` (never copied)."""
    return WeightedRows(np.ascontiguousarray(X), model.weight_)  # float32 stays float32


def match_modes(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Angles (degrees) between each reference direction (k, d) and the direction of ``other``
    (m, d) it is matched to, up to sign and order (the assignment maximising the summed
    |cosine|); 90 for a reference mode left without a match (m < k)."""
    from scipy.optimize import linear_sum_assignment

    cos = np.abs(reference @ other.T)
    rows, cols = linear_sum_assignment(-cos)
    out = np.full(len(reference), 90.0)
    out[rows] = np.degrees(np.arccos(np.clip(cos[rows, cols], 0.0, 1.0)))
    return out


def broken_stick(p: int) -> np.ndarray:
    """The broken-stick expectation of the k-th largest of ``p`` variance shares:
    ``(1/p) sum_{i=k}^{p} 1/i``."""
    inv = 1.0 / np.arange(1, p + 1)
    return np.cumsum(inv[::-1])[::-1] / p


def _leading(values: np.ndarray, threshold: np.ndarray) -> int:
    above = values > threshold
    return int(np.argmin(above)) if not above.all() else len(values)


def parallel_analysis(model, X, n_iter: int = 50, random_state=0) -> np.ndarray:
    """The 95th percentile, over ``n_iter`` cohorts whose every feature column was permuted
    between samples independently (the covariance destroyed, each feature's spread kept), of
    each mode's explained variance ratio (the model's weighted features), shape (k,).

    Only the ratios are needed, so each permuted cohort costs its n x n Gram matrix (float32,
    accumulated over blocks of columns: a cohort is never permuted whole) and one n x n
    eigendecomposition; permuting rows within a column keeps its mean, so the centred Gram
    is H G H."""
    rng = check_random_state(random_state)
    gen = np.random.default_rng(rng.randint(0, 2**31 - 1))
    flat = _weighted(model, X)
    n, d = flat.shape
    k = model.n_components_
    step = block_step(4 * n)  # float32 columns
    ratios = np.zeros((n_iter, k))
    for it in range(n_iter):
        gram = np.zeros((n, n), dtype=np.float64)
        for j in range(0, d, step):
            blk = gen.permuted(flat.columns(slice(j, j + step)).astype(np.float32), axis=0)
            gram += blk @ blk.T
        r = gram.mean(axis=0)  # H G H without the two n x n x n products
        var = np.linalg.eigvalsh(gram - r[:, None] - r[None, :] + r.mean())[::-1]
        var = var[var > 1e-10 * max(var[0], 1e-300)]
        share = (var / var.sum())[:k]
        ratios[it, : len(share)] = share
    return np.percentile(ratios, 95, axis=0)


def mode_stability(
    model,
    X,
    n_modes: int | None = None,
    n_boot: int = 200,
    n_parallel: int = 50,
    random_state=0,
    left_out=None,
    gram=None,
) -> Stability:
    """Bootstrap (``n_boot`` resamples with replacement) and leave-one-out stability of the
    first ``n_modes`` modes of ``model`` (fitted on the aligned shapes ``X``, (n, v, 4)), the
    broken-stick expectation and the parallel analysis (:class:`Stability`). ``left_out``:
    the shapes left out one at a time (default all; :func:`ssm_lib.shape.evaluation.
    left_out_subset` bounds them on large cohorts). ``gram``: the Gram matrix of ``X``
    weighted by the model's ``weight_``, if already computed (the leave-one-out's,
    :attr:`ssm_lib.shape.evaluation.LooErrors.gram`): one pass over the cohort fewer."""
    rng = check_random_state(random_state)
    flat = _weighted(model, X)
    n = flat.shape[0]
    k = min(int(n_modes or model.n_components_), model.n_components_)
    ref = _directions(model, k)
    # once: every refit below is a resample of these rows
    gram = flat.given_gram(gram)
    boot = np.zeros((int(n_boot), k))
    for b in range(int(n_boot)):
        idx = rng.randint(0, n, n)
        while len(np.unique(idx)) < 3:  # a model needs shapes that differ
            idx = rng.randint(0, n, n)
        boot[b] = match_modes(ref, _pca_rows(flat, idx, k + 2, gram)[0])
    left = range(n) if left_out is None else [int(i) for i in left_out]
    loo = np.zeros((len(left), k))
    for row, i in enumerate(left):
        loo[row] = match_modes(ref, _pca_rows(flat, np.r_[0:i, i + 1 : n], k + 2, gram)[0])
    stick = broken_stick(model.n_components_)[:k]
    par = parallel_analysis(model, X, n_parallel, rng)[:k]
    ratio = np.asarray(model.explained_variance_ratio_[:k])
    return Stability(boot, loo, stick, par, _leading(ratio, stick), _leading(ratio, par))


def stability_dataset(st: Stability, model):
    """The stability as a dataset over ``mode`` (the ``pca`` entry's ``stability``)."""
    import xarray as xr

    k = st.bootstrap.shape[1]
    return xr.Dataset(
        {
            "bootstrap_angle_median": ("mode", np.median(st.bootstrap, axis=0), {"units": "deg"}),
            "bootstrap_angle_p90": (
                "mode",
                np.percentile(st.bootstrap, 90, axis=0),
                {"units": "deg"},
            ),
            "loo_angle_median": ("mode", np.median(st.loo, axis=0), {"units": "deg"}),
            "loo_angle_max": ("mode", st.loo.max(axis=0), {"units": "deg"}),
            "explained_variance_ratio": ("mode", model.explained_variance_ratio_[:k]),
            "broken_stick": ("mode", st.broken_stick, {"long_name": "broken-stick expectation"}),
            "parallel_p95": (
                "mode",
                st.parallel,
                {"long_name": "95th percentile of permuted cohorts' variance ratio"},
            ),
        },
        coords={"mode": np.arange(1, k + 1)},
        attrs={
            "n_bootstrap": int(len(st.bootstrap)),
            "n_broken_stick": st.n_broken_stick,
            "n_parallel": st.n_parallel,
            "title": "stability of the modes: bootstrap and leave-one-out angles to the "
            "full-data modes (matched up to sign and order), broken stick, parallel analysis",
        },
    )
