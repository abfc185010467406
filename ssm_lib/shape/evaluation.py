"""The shape model's evaluation as ShapeWorks defines it, in mm: compactness (cumulative explained
variance ratio), generalization (leave-one-out reconstruction error against the number of modes),
specificity (distance of random model shapes to the nearest training shape), and the errors of
reconstructions with n modes (point, GSDF and ostium boundary)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import xarray as xr
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted

from ssm_lib.shape.model import (
    ShapeModel,
    WeightedRows,
    _as_shapes,
    _generate_quiet,
    block_step,
    point_distance,
)


class Curve(NamedTuple):
    """An evaluation curve against the number of modes: ``n_modes`` (m,), ``mean`` (m,) mm,
    ``std`` (m,) mm over the evaluated shapes, ``values`` (n_eval, m) mm per evaluated shape."""

    n_modes: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    values: np.ndarray


# --------------------------------------------------------------------------- evaluation
def compactness(model: ShapeModel) -> np.ndarray:
    """Cumulative explained variance ratio: element m - 1 is the fraction of the total variance
    the first m modes explain, shape (n_components,)."""
    check_is_fitted(model, "components_")
    return np.cumsum(model.explained_variance_ratio_)


def generalization(
    X,
    max_modes: int | None = None,
    model: ShapeModel | None = None,
    samples: Sequence[int] | None = None,
    loo: LooErrors | None = None,
) -> Curve:
    """Leave-one-out generalization (ShapeWorks): how well a model of the others describes an
    unseen shape.

    For each left-out shape, a model with the parameters of ``model`` is fitted on the others,
    the left-out shape is reconstructed from its first m scores, and the error is the mean
    point distance (x, y, z, mm) to it, for m = 1..max_modes.

    Parameters
    ----------
    X : ndarray of shape (n_samples, n_vertices, 4)
        Aligned shapes (mm).
    max_modes : int, optional
        Largest number of modes (default and at most n_samples - 2, all modes of n - 1 shapes).
    model : ShapeModel, optional
        Whose parameters (gsdf_weight, svd_solver, random_state) to use; default ShapeModel().
    samples : sequence of int, optional
        Only leave these out (default all), to bound the cost on large cohorts.
    loo : LooErrors, optional
        The errors of :func:`loo_errors`, if already computed for these shapes (it is used
        when it left out the same shapes with at least ``max_modes`` modes).

    Returns
    -------
    Curve
        ``values`` of shape (n_left_out, max_modes).
    """
    x = _as_shapes(X)
    m_max, left = _loo_plan(len(x), max_modes, samples)
    if loo is None or loo.left != left or loo.values.shape[1] < m_max:
        loo = loo_errors(x, m_max, model, left)
    values = loo.overall()[:, :m_max]
    return Curve(np.arange(1, m_max + 1), values.mean(axis=0), values.std(axis=0), values)


class LooErrors(NamedTuple):
    """Leave-one-out reconstruction errors (mm): the shapes ``left`` out, and ``values``
    (n_left, m_max, 3), each left-out shape's :func:`block_errors` with m = 1..m_max modes of a
    model of the others; ``n_parent`` of the ``n_vertices`` rows are the parent grid's;
    ``gram``: the Gram matrix of all the weighted shapes it was computed from (n, n), which
    :func:`ssm_lib.shape.stability.mode_stability` takes rather than computing it again."""

    left: list[int]
    values: np.ndarray
    n_parent: int
    n_vertices: int
    gram: np.ndarray | None = None

    def overall(self) -> np.ndarray:
        """The mean point distance over every row, (n_left, m_max): the blocks' means
        weighted by their rows."""
        parent, vessel = self.values[..., 0], self.values[..., 1]
        nv = self.n_vertices - self.n_parent
        if nv == 0:
            return parent
        return (self.n_parent * parent + nv * vessel) / self.n_vertices


def loo_errors(
    X,
    max_modes: int | None = None,
    model: ShapeModel | None = None,
    samples: Sequence[int] | None = None,
) -> LooErrors:
    """The leave-one-out reconstructions' errors per block, computed once for both
    :func:`generalization` and :func:`block_evaluation` (pass it as their ``loo``).
    Parameters as :func:`generalization`'s."""
    x = _as_shapes(X)
    m_max, left = _loo_plan(len(x), max_modes, samples)
    base = ShapeModel() if model is None else model
    npar = x.shape[1] - int(base.vessel_points)
    values = np.empty((len(left), m_max, 3))
    x = np.ascontiguousarray(x)
    gram = WeightedRows(x, base._weights(x.shape[1])).gram()
    for row, m, shape, truth in _loo_reconstructions(x, model, m_max, left, gram):
        values[row, m] = block_errors(npar, shape, truth)
    return LooErrors(left, values, npar, x.shape[1], gram)


def left_out_subset(n: int, most: int = 0) -> list[int] | None:
    """The shapes a leave-one-out computation leaves out on a cohort of ``n``: all (None) when
    ``most`` is 0 or at least ``n``, else ``most`` of them evenly spaced in sample order
    (deterministic). Its mean estimates the full leave-one-out mean; the error of that
    shortcut is measured in ``benchmarks/bench_scale.py --loo``."""
    if most <= 0 or most >= n:
        return None
    return np.unique(np.linspace(0, n - 1, int(most)).round().astype(int)).tolist()


def _loo_plan(n: int, max_modes, samples) -> tuple[int, list[int]]:
    if n < 3:
        raise ValueError(f"leave-one-out needs at least 3 shapes, got {n}")
    most = n - 2
    m_max = most if max_modes is None else min(int(max_modes), most)
    if m_max < 1:
        raise ValueError(f"max_modes={max_modes} must be at least 1")
    return m_max, list(range(n)) if samples is None else [int(i) for i in samples]


def _loo_reconstructions(x: np.ndarray, model, m_max: int, left: Sequence[int], gram=None):
    """For each left-out shape (row, in ``left`` order) and m = 0..m_max - 1: (row, m, its
    reconstruction from the first m + 1 modes of a model of the others, the shape itself).

    The model of the others is the PCA of their weighted shapes (``model``'s weights), done
    through the Gram matrix G = A A^T of all n weighted shapes, computed once: the others'
    centred Gram H G H has the eigenvectors u_j and eigenvalues l_j, their modes are
    B^T u_j / sqrt(l_j) (B: the others, centred), and the left-out shape's scores come from G's
    column too. Each left-out shape then costs an (n - 1) x (n - 1) eigendecomposition and one
    (d, n) x (n, m_max) product, not a fit of n - 1 shapes (n^2 d, several seconds each at
    n = 384 and d = 40,000). It is the exact leave-one-out of a full-SVD fit (equal to 1e-9 mm,
    ``tests/test_model.py``); a mode's sign does not change a reconstruction. ``gram``: G
    if already computed."""
    base = ShapeModel() if model is None else model
    n, v, f = x.shape
    w = base._weights(v)
    a = WeightedRows(np.ascontiguousarray(x), w)  # the weighted shapes, never copied whole
    gram = a.given_gram(gram)
    total = a.column_sum()
    for row, i in enumerate(left):
        keep = np.r_[0:i, i + 1 : n]
        g = gram[np.ix_(keep, keep)]
        r = g.mean(axis=0)  # (others' mean) . each other, = O mu
        c = r.mean()  # mu . mu
        lam, u = np.linalg.eigh(g - r[:, None] - r[None, :] + c)
        order = np.argsort(lam)[::-1][:m_max]
        lam, u = lam[order], u[:, order]
        gi = gram[keep, i]  # each other . the left-out shape
        t = gi - r - gi.mean() + c  # B (a_i - mu)
        good = lam > 1e-12 * max(lam[0], 1e-300)
        scale = np.where(good, 1.0 / np.sqrt(np.where(good, lam, 1.0)), 0.0)
        s = (u.T @ t) * scale  # the left-out shape's scores (mm, weighted)
        cum = np.cumsum(u * (s * scale), axis=1)  # (n - 1, m_max): B^T cum[:, m] = its recon
        mu = (total - a.row(i)) / (n - 1)
        coef = np.zeros((n, m_max))
        coef[keep] = cum
        rec = a.t_dot(coef) - np.outer(mu, cum.sum(axis=0))  # (d, m_max), centred
        for m in range(m_max):
            yield row, m, (mu + rec[:, m]).reshape(v, f) / w, x[i]


# --------------------------------------------------------------------------- per block
#: the blocks of a whole-aorta model, as its evaluation reports them (all mm)
BLOCKS = ("parent", "vessel_centerline", "vessel_radius")


def block_errors(n_parent: int, shapes, truth) -> np.ndarray:
    """Errors (mm) of ``shapes`` against ``truth`` (..., n_vertices, 4) per block, shape (...,
    3): the parent rows' mean point distance, the vessel rows' mean point distance and their
    radii's mean absolute error (NaN for the vessel blocks when there are no vessel rows)."""
    a, b = np.asarray(shapes), np.asarray(truth)
    parent = point_distance(a[..., :n_parent, :], b[..., :n_parent, :]).mean(axis=-1)
    if a.shape[-2] == n_parent:
        nan = np.full(parent.shape, np.nan)
        return np.stack([parent, nan, nan], axis=-1)
    va, vb = a[..., n_parent:, :], b[..., n_parent:, :]
    return np.stack(
        [
            parent,
            point_distance(va, vb).mean(axis=-1),
            np.abs(va[..., 3] - vb[..., 3]).mean(axis=-1),
        ],
        axis=-1,
    )


def block_evaluation(
    model: ShapeModel,
    X,
    max_modes: int | None = None,
    samples: Sequence[int] | None = None,
    loo: LooErrors | None = None,
) -> xr.Dataset:
    """A whole-aorta model's account per block (:data:`BLOCKS`) against the number of modes:

    - ``variance_explained(n_modes, block)``: the fraction of the block's total variance in the
      training shapes that their reconstructions from the first n modes keep (1 - residual sum
      of squares / total sum of squares, unweighted mm; the parent block over x, y, z, the
      centerline over the vessel points' x, y, z, the radius over their radii);
    - ``reconstruction(n_modes, block)``: mean over the training shapes of :func:`block_errors`
      of their reconstructions (mm);
    - ``generalization(n_modes, block)``: the same for leave-one-out reconstructions (mm; n_modes
      up to n - 2; NaN beyond, or for fewer than 3 shapes).

    ``n_modes`` runs from 0 to the model's modes, or to ``max_modes``; ``samples``: the shapes
    left out (default all); ``loo``: as :func:`generalization`'s.
    """
    check_is_fitted(model, "components_")
    x = model._check(X)
    npar = model.n_parent_
    k = model.n_components_
    scores = model.transform(x)
    mean = x.mean(axis=0, dtype=np.float64)
    # blocks of samples (~16 MB of shapes each): no array the size of the cohort is made
    step = block_step(8 * x.shape[1] * x.shape[2])
    blocks = [slice(i, i + step) for i in range(0, len(x), step)]

    def sums(d: np.ndarray) -> np.ndarray:
        return np.array(
            [
                (d[:, :npar, :3] ** 2).sum(),
                (d[:, npar:, :3] ** 2).sum(),
                (d[:, npar:, 3] ** 2).sum(),
            ]
        )

    total = sum(sums(x[b] - mean) for b in blocks)
    ms = np.arange(0, (k if max_modes is None else min(k, int(max_modes))) + 1)
    explained = np.empty((len(ms), 3))
    recon = np.empty((len(ms), 3))
    for row, m in enumerate(ms):
        residual, errors = np.zeros(3), np.zeros(3)
        for b in blocks:
            xb = x[b]
            r = (
                model.inverse_transform(scores[b, :m])
                if m
                else np.broadcast_to(model.mean_, xb.shape)
            )
            residual += sums(xb - r)
            errors += block_errors(npar, r, xb).sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            explained[row] = 1.0 - residual / total
        recon[row] = errors / len(x)
    gen = np.full((len(ms), 3), np.nan)
    if len(x) >= 3:
        m_max, left = _loo_plan(len(x), max_modes, samples)
        if loo is None or loo.left != left or loo.values.shape[1] < m_max:
            loo = loo_errors(x, m_max, model, left)
        gen[1 : m_max + 1] = loo.values[:, :m_max].mean(axis=0)
    coords = {"n_modes": ms, "block": np.array(BLOCKS, dtype=object)}
    return xr.Dataset(
        {
            "variance_explained": (("n_modes", "block"), explained, {"units": "1"}),
            "reconstruction": (("n_modes", "block"), recon, {"units": "mm"}),
            "generalization": (("n_modes", "block"), gen, {"units": "mm"}),
        },
        coords=coords,
        attrs={"title": "the model per block: parent, vessel centerline, vessel radius"},
    )


def specificity(
    model: ShapeModel,
    X_train,
    n_modes: Sequence[int] | None = None,
    n_samples: int = 200,
    random_state=0,
    candidates: int = 0,
) -> Curve:
    """Specificity (ShapeWorks): do the model's random shapes look like real ones?

    For each m, ``n_samples`` shapes are drawn from a normal distribution in the first m modes
    (scores ``N(0, explained_variance_)``; the same draws for every m, nested), and each one's
    mean point distance (x, y, z, mm) to its nearest training shape is measured.

    Parameters
    ----------
    model : fitted ShapeModel
    X_train : ndarray of shape (n_train, n_vertices, 4)
        The training shapes (aligned, mm).
    n_modes : sequence of int, optional
        Mode counts to evaluate (default 1..n_components).
    n_samples : int
        Random shapes per mode count.
    random_state : int, RandomState or None
    candidates : int
        0 (default): the exact nearest over every training shape, a cost of n_samples x
        n_train meshes per mode count. k > 0: the nearest among each random shape's k nearest
        training shapes by root-mean-square point distance, which comes from the scores at
        almost no cost (:func:`rms_distances`); the mean distance is at most the RMS one
        (Jensen), so the shortlist holds the shapes close by both. It never reports less than
        the exact value; how much more is measured by ``benchmarks/bench_scale.py --spec``.

    Returns
    -------
    Curve
        ``values`` of shape (n_samples, len(n_modes)): each random shape's distance.
    """
    check_is_fitted(model, "components_")
    x = model._check(X_train, "X_train")
    ms = (
        np.arange(1, model.n_components_ + 1)
        if n_modes is None
        else np.asarray([int(m) for m in n_modes])
    )
    if ms.size == 0 or ms.min() < 1 or ms.max() > model.n_components_:
        raise ValueError(f"n_modes must lie in 1..{model.n_components_}, got {ms.tolist()}")
    rng = check_random_state(random_state)
    z = rng.standard_normal((int(n_samples), int(ms.max())))
    k = int(candidates)
    shortlist = 0 < k < len(x)
    xt = x[..., :3]  # a view: each training shape is made float64 when it is compared
    terms = _rms_terms(model, x, int(ms.max())) if shortlist else None
    values = np.empty((int(n_samples), len(ms)))
    for col, m in enumerate(ms):
        shapes = _generate_quiet(model, z[:, :m])[..., :3]  # normal draws pass 3 sd
        if shortlist:
            rms = _rms_from_terms(terms, z[:, :m] * np.sqrt(model.explained_variance_[:m]))
            near = np.argpartition(rms, k - 1, axis=1)[:, :k]
            values[:, col] = nearest_among(shapes, xt, near)
        else:
            values[:, col] = nearest_distance(shapes, xt)
    return Curve(ms, values.mean(axis=0), values.std(axis=0), values)


def rms_distances(model: ShapeModel, X, scores) -> np.ndarray:
    """The root-mean-square point distance (x, y, z, mm) of each shape the model makes from
    ``scores`` (c, j) to each shape of ``X`` (n, v, 4), shape (c, n), without making a mesh:
    with y = mu + S C (C: the first j modes' x, y, z, unweighted), |y - x_i|^2 = |mu - x_i|^2
    + 2 s . C (mu - x_i) + s C C^T s, whose terms are (n,), (j, n) and (j, j) products."""
    s = np.atleast_2d(np.asarray(scores, dtype=np.float64))
    return _rms_from_terms(_rms_terms(model, model._check(X), s.shape[1]), s)


def _rms_terms(model: ShapeModel, x: np.ndarray, j: int):
    """|mu - x_i|^2 (n,), C (mu - x_i) (j, n) and C C^T (j, j) of :func:`rms_distances`, for
    the first j modes (any first m <= j of them are their leading rows and block)."""
    n, v = len(x), model.n_vertices_
    c = np.zeros((j, v, 4))
    c[..., :3] = model.components_[:j, :, :3] / model.weight_[:, :3]
    cf = c.reshape(j, -1)
    mu = np.zeros((v, 4))
    mu[:, :3] = model.mean_[:, :3]
    cx, e = np.empty((n, j)), np.empty(n)
    step = block_step(8 * v * 4)
    for i in range(0, n, step):  # float64 blocks of the (float32 or float64) shapes
        blk = x[i : i + step].astype(np.float64)
        cx[i : i + step] = blk.reshape(-1, v * 4) @ cf.T
        xyz = blk[..., :3]
        e[i : i + step] = np.einsum("nvk,nvk->n", xyz, xyz) - 2.0 * np.einsum(
            "nvk,vk->n", xyz, mu[:, :3]
        )
    p = (cf @ mu.ravel())[:, None] - cx.T
    e += float((mu * mu).sum())
    return e, p, cf @ cf.T, v


def _rms_from_terms(terms, s: np.ndarray) -> np.ndarray:
    e, p, q, v = terms
    m = s.shape[1]
    sq = e[None] + 2.0 * (s @ p[:m]) + np.einsum("cj,jk,ck->c", s, q[:m, :m], s)[:, None]
    return np.sqrt(np.maximum(sq, 0.0) / v)


def nearest_among(shapes: np.ndarray, train: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """For each shape (c, v, 3), its mean point distance (mm) to the nearest of its own
    ``candidates`` (c, k), indices into ``train`` (n, v, 3): each training shape is visited
    once, for the shapes that list it."""
    shapes = np.ascontiguousarray(shapes, dtype=np.float64)
    g2 = np.einsum("cvk,cvk->cv", shapes, shapes)
    best = np.full(len(shapes), np.inf)
    for t in np.unique(candidates):
        rows = np.flatnonzero((candidates == t).any(axis=1))
        x = np.asarray(train[t], dtype=np.float64)
        d2 = g2[rows] + np.einsum("vk,vk->v", x, x)[None]
        d2 -= 2.0 * np.einsum("cvk,vk->cv", shapes[rows], x)
        np.maximum(d2, 0.0, out=d2)
        best[rows] = np.minimum(best[rows], np.sqrt(d2, out=d2).mean(axis=1))
    return best


def nearest_distance(shapes: np.ndarray, train: np.ndarray) -> np.ndarray:
    """For each shape (c, v, 3), its mean point distance (mm) to the nearest of ``train``
    (n, v, 3). The squared distances come from ``|a|^2 + |b|^2 - 2 a.b`` per vertex, over
    one training shape at a time (an (c, v) array, not a (c, n, v, 3) one): about 6 times
    faster than differencing, equal to it within 1e-9 mm on aortas (``tests/test_model.py``).
    """
    shapes = np.ascontiguousarray(shapes, dtype=np.float64)
    g2 = np.einsum("cvk,cvk->cv", shapes, shapes)
    best = np.full(len(shapes), np.inf)
    for x in train:
        x = np.asarray(x, dtype=np.float64)
        d2 = g2 + np.einsum("vk,vk->v", x, x)[None] - 2.0 * np.einsum("cvk,vk->cv", shapes, x)
        np.maximum(d2, 0.0, out=d2)
        np.minimum(best, np.sqrt(d2, out=d2).mean(axis=1), out=best)
    return best


def reconstruction_errors(
    model: ShapeModel,
    X,
    faces,
    n_modes_list: Sequence[int],
    sample_ids: Sequence[str] | None = None,
    hausdorff_step: float = 0.05,
) -> xr.Dataset:
    """Errors of each shape rebuilt from its first n modes (stage 11).

    Parameters
    ----------
    model : fitted ShapeModel
    X : ndarray of shape (n_samples, n_vertices, 4)
        The aligned shapes (mm).
    faces : int ndarray of shape (n_face, 3)
        The grid's triangulation (the ostium contours are GSDF zero level sets on it).
    n_modes_list : sequence of int
        Mode counts, each in 0..n_components (0 is the mean shape).
    sample_ids : sequence of str, optional
        Ids of the rows of X (default "0", "1", ...).
    hausdorff_step : float
        The contours are resampled every ``hausdorff_step`` mm for the Hausdorff distance, which
        is then exact within ``hausdorff_step / 2`` mm.

    Returns
    -------
    xarray.Dataset
        dims ``sample`` and ``n_modes``; ``error_mean`` and ``error_max``: mean and largest point
        distance (x, y, z, mm) to the original over the parent grid; for a whole-aorta model
        also ``vessel_centerline_error`` and ``vessel_radius_error`` (mm, :func:`block_errors`); ``gsdf_error``: mean absolute GSDF error (mm);
        ``ostium_error``: Hausdorff distance (mm) between the GSDF zero level sets (ostium
        contours) of the original and the reconstruction: 0 when neither has a contour, **inf**
        when only one has (an ostium lost or invented).
    """
    from ssm_lib.shape.generate import contour_hausdorff, shape_mesh, zero_level_set

    x = model._check(X)
    ns = [int(m) for m in n_modes_list]
    if any(not 0 <= m <= model.n_components_ for m in ns):
        raise ValueError(f"n_modes_list must lie in 0..{model.n_components_}, got {ns}")
    ids = [str(i) for i in range(len(x))] if sample_ids is None else [str(s) for s in sample_ids]
    if len(ids) != len(x):
        raise ValueError(f"{len(ids)} sample ids for {len(x)} shapes")
    faces = np.asarray(faces)
    scores = model.transform(x)
    npar = model.n_parent_
    names = ["error_mean", "error_max", "gsdf_error", "ostium_error"]
    if npar < x.shape[1]:
        names += ["vessel_centerline_error", "vessel_radius_error"]
    out = {name: np.empty((len(x), len(ns))) for name in names}
    for i in range(len(x)):
        ref = zero_level_set(shape_mesh(x[i, :npar], faces))
        for col, m in enumerate(ns):
            rec = model.inverse_transform(scores[i, :m])
            d = point_distance(rec[:npar], x[i, :npar])
            out["error_mean"][i, col] = d.mean()
            out["error_max"][i, col] = d.max()
            out["gsdf_error"][i, col] = np.abs(rec[:npar, 3] - x[i, :npar, 3]).mean()
            out["ostium_error"][i, col] = contour_hausdorff(
                ref, zero_level_set(shape_mesh(rec[:npar], faces)), step=hausdorff_step
            )
            if npar < x.shape[1]:
                _, vc, vr = block_errors(npar, rec, x[i])
                out["vessel_centerline_error"][i, col] = vc
                out["vessel_radius_error"][i, col] = vr
    long = {
        "vessel_centerline_error": "mean point distance of the head vessels' centerlines",
        "vessel_radius_error": "mean absolute error of the head vessels' radii",
        "error_mean": "mean point distance to the original",
        "error_max": "largest point distance to the original",
        "gsdf_error": "mean absolute GSDF error",
        "ostium_error": "Hausdorff distance between the original's and the "
        "reconstruction's ostium contours (GSDF = 0); inf when only one "
        "has a contour",
    }
    return xr.Dataset(
        {
            k: (("sample", "n_modes"), v, {"long_name": long[k], "units": "mm"})
            for k, v in out.items()
        },
        coords={
            "sample": ("sample", np.array(ids, dtype=object)),
            "n_modes": (
                "n_modes",
                np.asarray(ns, dtype=np.int64),
                {"long_name": "number of modes used"},
            ),
        },
    )
