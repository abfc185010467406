"""The shape model: PCA over (x, y, z, GSDF) on the common grid (:class:`ShapeModel`).
 A shape is the array (n_vertices, 4) of x, y, z and GSDF (all
mm) on the common (xi, eta) grid, after alignment. The GSDF column is multiplied by ``gsdf_weight``
before PCA (the *weighted space*), so the weight sets how much the branch positions count against
the vessel geometry; results come back in mm (un-weighted).

The whole-aorta model appends a second block: the head vessels' centerline points, as the last
``vessel_points`` rows of a shape, whose four features are x, y, z and the radius (mm). Their
coordinates are weighted by ``vessel_weight`` and their radii by ``radius_weight``: the weight of
each (row, feature) is ``weight_`` (n_vertices, 4), the parent rows' ``(1, 1, 1, gsdf_weight)``
being ``feature_weight_``. With ``vessel_points=0`` (the default) the model is the thesis's.

Conventions (also in the ``convention`` attribute of :meth:`ShapeModel.to_dataset`):

- ``w = weight_``: ``feature_weight_ = (1, 1, 1, gsdf_weight)`` on the parent rows,
  ``(vessel_weight, vessel_weight, vessel_weight, radius_weight)`` on the vessel rows.
- ``components_`` (k, v, 4) flattened to (k, 4 v) (C order: vertex-major, then feature) are
  orthonormal rows of the weighted space.
- ``scores = sum over (vertex, feature) of (X * w - mean_ * w) * components_[k]`` (mm).
- a shape is ``(mean_ * w + sum_k scores[k] * components_[k]) / w``, per feature.
- a weight of ``c`` standard deviations on mode k is the score ``c * sqrt(explained_variance_[k])``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import xarray as xr
from sklearn.base import BaseEstimator
from sklearn.decomposition import PCA
from sklearn.utils.validation import check_is_fitted

__all__ = [
    "CONVENTION",
    "FEATURES",
    "Projection",
    "ShapeModel",
    "WeightedRows",
    "point_distance",
]

from ssm_lib.shape import FEATURES  # noqa: E402  (re-exported: the model's feature order)

CONVENTION = (
    "w = weight(vertex, feature); components(mode, vertex, feature) are orthonormal (flattened "
    "over vertex then feature) in the weighted space; scores[sample, k] = sum over (vertex, "
    "feature) of (shape * w - mean * w) * components[k]; a shape is (mean * w + sum_k scores[k] * "
    "components[k]) / w per feature (mm); generating with weight c standard deviations on mode k "
    "uses score c * sqrt(explained_variance[k])"
)
#: "auto" switches to the randomized solver above this many samples (and features). Measured by
#: benchmarks/bench_pca.py on 1,000 x 40,000 (2 shared cores): full SVD 16-64 s and 970 MB,
#: randomized 3.3-7 s and 380 MB, the kept modes' total variance within 0.001 % of the full SVD's.
AUTO_RANDOMIZED_MIN = 500
_SD_WARN = 3.0
#: bytes of a block of the cohort a computation makes at once (its rows or columns, weighted
#: or centred): 16 MB, so that no second array the size of the cohort is made
BLOCK_BYTES = 2**24


def block_step(item_bytes: int) -> int:
    """How many rows (or columns) of ``item_bytes`` each make one block of
    :data:`BLOCK_BYTES` (at least 1)."""
    return max(1, BLOCK_BYTES // max(1, int(item_bytes)))


def _json(value: Any) -> str:
    """Sorted-key JSON for a provenance attribute (netCDF attributes cannot hold dicts)."""
    return json.dumps(
        value,
        sort_keys=True,
        separators=(",", ":"),
        ensure_ascii=False,
        allow_nan=False,
        default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o),
    )


class Projection(NamedTuple):
    """A shape placed in the cohort (:meth:`ShapeModel.project`).

    ``scores`` (n, k) mm; ``z_scores`` (n, k): scores in standard deviations of each mode;
    ``mahalanobis`` (n,): sqrt of the sum of squared z-scores (the training cohort has mean
    sqrt(k) roughly); ``residual`` (n,): mean point distance (mm) between the shape and its
    reconstruction from all kept modes (how much of it the model cannot describe).
    """

    scores: np.ndarray
    z_scores: np.ndarray
    mahalanobis: np.ndarray
    residual: np.ndarray


#: the dtypes shapes are used in as given; any other is converted to float64
SHAPE_DTYPES = (np.float64, np.float32)


def _as_shapes(X, name: str = "X") -> np.ndarray:
    """X checked: (n, v, 4), finite. float32 shapes (the registry stores them to float32's
    precision) are kept as they are, half the memory of float64: every computation on them
    goes by blocks of rows or columns, each made float64, never the cohort at once."""
    x = np.asarray(X)
    if x.dtype not in SHAPE_DTYPES:
        x = x.astype(np.float64)
    if x.ndim != 3 or x.shape[2] != len(FEATURES):
        raise ValueError(
            f"{name} must have shape (n_samples, n_vertices, 4) with features "
            f"{list(FEATURES)}, got {x.shape}"
        )
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return x


def _centred_svd(a: np.ndarray, rebuild: np.ndarray | None = None):
    """The mean (d,), singular values (r,) and right singular vectors (r, d) of the rows of
    ``a`` (n, d), r = min(n, d), as scikit-learn's full-SVD PCA gives them (LAPACK's gesdd; each
    vector's largest entry positive), with ``a`` centred and then overwritten in place by
    LAPACK: the only cohort-sized array made is the vectors (sklearn's PCA makes a copy of the
    centred cohort for LAPACK besides, and its sign fix two more temporaries).

    ``rebuild`` (d,): afterwards ``a`` holds its rows again, divided by ``rebuild``: each row is
    ``(mean + u_i s V) / rebuild``, exact to float64's rounding (all r vectors are kept),
    written back a block of columns at a time."""
    from scipy import linalg

    mean = a.mean(axis=0)
    a -= mean
    u, s, vt = linalg.svd(a, full_matrices=False, overwrite_a=True, check_finite=False)
    if rebuild is not None:
        us = u * s
        step = block_step(8 * len(a))
        for j in range(0, a.shape[1], step):
            cols = slice(j, j + step)
            np.matmul(us, vt[:, cols], out=a[:, cols])
            a[:, cols] += mean[cols]
            a[:, cols] /= rebuild[cols]
    for row in vt:  # sklearn's svd_flip(u_based_decision=False), a row at a time
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1.0
    return mean, s, vt


class WeightedRows:
    """The weighted data matrix ``A = X * weight`` (n, d) of shapes X (n, v, 4), as the products
    the Gram-matrix methods (leave-one-out, stability) need, each computed from X block by
    block: A itself, a second cohort-sized array, is never made.

    ``x``: C-contiguous float64 or float32 (kept as it is, each block made float64), so that
    its rows are a (n, d) view, not a copy; ``weight``: (v, 4)."""

    def __init__(self, x: np.ndarray, weight: np.ndarray):
        x = np.asarray(x)
        self.x = (x if x.dtype in SHAPE_DTYPES else x.astype(np.float64)).reshape(len(x), -1)
        self.w = np.asarray(weight, dtype=np.float64).ravel()
        self.shape = self.x.shape

    def _column_blocks(self):
        n, d = self.x.shape
        step = block_step(8 * n)
        return (slice(j, min(j + step, d)) for j in range(0, d, step))

    def columns(self, cols: slice) -> np.ndarray:
        """A[:, cols], a new array."""
        return self.x[:, cols] * self.w[cols]

    def gram(self) -> np.ndarray:
        """A A^T, (n, n)."""
        n = len(self.x)
        g = np.zeros((n, n))
        for cols in self._column_blocks():
            b = self.columns(cols)
            g += b @ b.T
        return g

    def given_gram(self, gram=None) -> np.ndarray:
        """``gram`` (A A^T computed elsewhere, checked to be (n, n)), or :meth:`gram` when None."""
        if gram is None:
            return self.gram()
        gram = np.asarray(gram, dtype=np.float64)
        n = len(self.x)
        if gram.shape != (n, n):
            raise ValueError(f"the Gram matrix is {gram.shape}, not ({n}, {n}) for {n} shapes")
        return gram

    def row(self, i: int) -> np.ndarray:
        """A[i], (d,)."""
        return self.x[i] * self.w

    def column_sum(self) -> np.ndarray:
        """A summed over the rows, (d,)."""
        return self.x.sum(axis=0, dtype=np.float64) * self.w

    def t_dot(self, coef: np.ndarray) -> np.ndarray:
        """A^T coef for coef (n,) or (n, m): (d,) or (d, m); A^T = diag(w) X^T."""
        coef = np.asarray(coef, dtype=np.float64)
        out = np.empty((self.shape[1],) + coef.shape[1:])
        for cols in self._column_blocks():  # float32 rows are made float64 a block at a time
            out[cols] = self.x[:, cols].T.astype(np.float64) @ coef
        return out * (self.w if out.ndim == 1 else self.w[:, None])


def point_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-vertex Euclidean distance (mm) between the x, y, z of shapes a and b, shape (..., v)."""
    return np.linalg.norm(np.asarray(a)[..., :3] - np.asarray(b)[..., :3], axis=-1)


class ShapeModel(BaseEstimator):
    """PCA shape model over (x, y, z, GSDF), scikit-learn style.

    Parameters
    ----------
    n_components : int, float in (0, 1) or None
        Modes to keep. None keeps all modes of variation: ``min(n_samples - 1, n_features)``
        (a cohort of n shapes spans at most n - 1 directions around its mean). A float keeps the
        fewest modes explaining that fraction of the variance (full SVD).
    gsdf_weight : float > 0
        Weight of the GSDF column against the coordinates (both mm) in the PCA.
    svd_solver : {"auto", "full", "randomized", "arpack", "covariance_eigh"}
        Passed to :class:`sklearn.decomposition.PCA`, except "auto": the randomized solver when
        ``min(n_samples, n_features) > 500`` and an integer ``n_components`` below 80 % of that,
        else the full SVD. The randomized SVD keeps the variance of the kept modes within 0.1 % of
        the full SVD's on low-rank + noise data (``benchmarks/bench_pca.py``).
    random_state : int, RandomState or None
        Seed of the randomized solver.
    vessel_points : int >= 0
        The last ``vessel_points`` rows of a shape are head-vessel centerline points with
        features x, y, z, radius (0: no vessel block).
    vessel_weight, radius_weight : float > 0
        Weights of the vessel points' coordinates and of their radii against the parent's
        coordinates.

    Attributes
    ----------
    mean_ : ndarray of shape (n_vertices, 4)
        Mean shape (mm).
    components_ : ndarray of shape (n_components, n_vertices, 4)
        Modes in the weighted space; ``components_.reshape(k, -1)`` has orthonormal rows.
    explained_variance_ : ndarray of shape (n_components,)
        Variance of the training scores along each mode (mm^2, ddof = 1, weighted space).
    explained_variance_ratio_ : ndarray of shape (n_components,)
        Fraction of the total (weighted) variance per mode.
    singular_values_ : ndarray of shape (n_components,)
        Singular values of the centred weighted data matrix (mm).
    scores_ : ndarray of shape (n_samples, n_components)
        Training scores (mm).
    feature_weight_ : ndarray of shape (4,)
        ``(1, 1, 1, gsdf_weight)``, the parent rows' weights.
    weight_ : ndarray of shape (n_vertices, 4)
        The weight of every (row, feature): ``feature_weight_`` on the parent rows, ``(vw, vw,
        vw, rw)`` on the vessel rows.
    n_samples_, n_vertices_, n_components_ : int
    svd_solver_ : str
        The solver used ("auto" resolved).
    """

    def __init__(
        self,
        n_components=None,
        gsdf_weight: float = 1.0,
        svd_solver: str = "auto",
        random_state=0,
        vessel_points: int = 0,
        vessel_weight: float = 1.0,
        radius_weight: float = 1.0,
        copy: bool = True,
    ):
        self.n_components = n_components
        self.gsdf_weight = gsdf_weight
        self.svd_solver = svd_solver
        self.random_state = random_state
        self.vessel_points = vessel_points
        self.vessel_weight = vessel_weight
        self.radius_weight = radius_weight
        self.copy = copy

    def _weights(self, v: int) -> np.ndarray:
        """The (v, 4) weight of every (row, feature), checked."""
        for name in ("gsdf_weight", "vessel_weight", "radius_weight"):
            w = float(getattr(self, name))
            if not (np.isfinite(w) and w > 0):
                raise ValueError(
                    f"{name} must be a positive number, got {getattr(self, name)!r} "
                    "(a weight of 0 would make that feature unrecoverable)"
                )
        vp = int(self.vessel_points)
        if not 0 <= vp < v:
            raise ValueError(f"vessel_points={vp} must be between 0 and {v - 1} for {v} rows")
        weight = np.empty((v, 4))
        weight[: v - vp] = (1.0, 1.0, 1.0, float(self.gsdf_weight))
        vw = float(self.vessel_weight)
        weight[v - vp :] = (vw, vw, vw, float(self.radius_weight))
        return weight

    @property
    def n_parent_(self) -> int:
        """Rows of the parent grid (the first rows of a shape)."""
        check_is_fitted(self, "components_")
        return self.n_vertices_ - int(self.vessel_points)

    # ------------------------------------------------------------------ fitting
    def _resolve(self, n: int, p: int) -> tuple[Any, str]:
        if n < 2:
            raise ValueError(f"a shape model needs at least 2 samples, got {n}")
        most = min(n - 1, p)
        k = self.n_components
        if k is None:
            k = most
        elif isinstance(k, (float, np.floating)) and 0 < k < 1:
            k = float(k)  # a fraction of the variance: sklearn picks the count (full SVD)
        else:
            if isinstance(k, (float, np.floating)) and not float(k).is_integer():
                raise ValueError(f"n_components={k!r}: a float must lie in (0, 1)")
            k = int(k)
            if not 1 <= k <= most:
                raise ValueError(
                    f"n_components={k} must be between 1 and {most} "
                    f"(min(n_samples - 1, n_features) for {n} samples)"
                )
        solver = str(self.svd_solver)
        if solver == "auto":
            small = min(n, p)
            solver = (
                "randomized"
                if isinstance(k, int) and small > AUTO_RANDOMIZED_MIN and k < 0.8 * small
                else "full"
            )
        return k, solver

    def fit(self, X, y=None) -> ShapeModel:
        """Fit the model.

        Parameters
        ----------
        X : ndarray of shape (n_samples, n_vertices, 4)
            Aligned shapes, features x, y, z, gsdf (mm).
        y : ignored

        Returns
        -------
        self
        """
        x = _as_shapes(X)
        n, v, f = x.shape
        weight = self._weights(v)
        k, solver = self._resolve(n, v * f)
        full = solver == "full" and isinstance(k, int)
        in_place = full and not self.copy and x is X and x.dtype == np.float64
        in_place = in_place and x.flags.c_contiguous
        if in_place:  # X itself: weighted here, centred and factored, then written back
            a = x.reshape(n, v * f)
            a *= weight.ravel()
        else:
            a = (x * weight).reshape(n, v * f)  # a new array: centred and factored in place
        if full:
            mean, s, vt = _centred_svd(a, weight.ravel() if in_place else None)
            ev = s**2 / (n - 1)
            fit = (mean, vt, ev, ev / ev.sum(), s, k)
        else:
            pca = PCA(n_components=k, svd_solver=solver, copy=False, random_state=self.random_state)
            pca.fit(a)
            fit = (
                pca.mean_,
                pca.components_,
                pca.explained_variance_,
                pca.explained_variance_ratio_,
                pca.singular_values_,
                int(pca.n_components_),
            )
        del a
        mean, vt, ev, ratio, s, k_fit = fit
        # a float n_components can reach the null mode of the centred data
        kk = min(k_fit, n - 1)
        self.feature_weight_ = weight[0].copy()
        self.weight_ = weight
        self.mean_ = mean.reshape(v, f) / weight
        self.components_ = np.ascontiguousarray(vt[:kk].reshape(kk, v, f))
        self.explained_variance_ = np.asarray(ev[:kk], dtype=np.float64)
        self.explained_variance_ratio_ = np.asarray(ratio[:kk], dtype=np.float64)
        self.singular_values_ = np.asarray(s[:kk], dtype=np.float64)
        self.n_samples_ = n
        self.n_vertices_ = v
        self.n_components_ = kk
        self.svd_solver_ = solver
        self.scores_ = self.transform(x)
        return self

    def fit_transform(self, X, y=None) -> np.ndarray:
        """Fit and return the training scores (n_samples, n_components) in mm."""
        return self.fit(X).scores_.copy()

    # ------------------------------------------------------------------ using
    def _check(self, X, name="X") -> np.ndarray:
        check_is_fitted(self, "components_")
        x = _as_shapes(X, name)
        if x.shape[1] != self.n_vertices_:
            raise ValueError(
                f"{name} has {x.shape[1]} vertices; the model has "
                f"{self.n_vertices_} (remesh onto the model's grid first)"
            )
        return x

    def transform(self, X) -> np.ndarray:
        """Scores (mm) of shapes X (n_samples, n_vertices, 4): ndarray (n_samples, n_components).
        Computed in blocks of samples, so a large cohort is never copied whole."""
        x = self._check(X)
        c = self.components_.reshape(self.n_components_, -1)
        mean_w = (self.mean_ * self.weight_).ravel()
        out = np.empty((len(x), self.n_components_))
        step = block_step(8 * x.shape[1] * x.shape[2])
        for i in range(0, len(x), step):
            blk = (x[i : i + step] * self.weight_).reshape(len(x[i : i + step]), -1)
            blk -= mean_w
            out[i : i + step] = blk @ c.T
        return out

    def inverse_transform(self, scores) -> np.ndarray:
        """Shapes (mm) from scores.

        Parameters
        ----------
        scores : ndarray of shape (n, j) or (j,), j <= n_components
            Scores of the first j modes (the others are 0): reconstruction from j modes.

        Returns
        -------
        ndarray of shape (n, n_vertices, 4), or (n_vertices, 4) for 1-D scores.
        """
        check_is_fitted(self, "components_")
        s = np.asarray(scores, dtype=np.float64)
        one = s.ndim == 1
        s = np.atleast_2d(s)
        if s.ndim != 2 or s.shape[1] > self.n_components_:
            raise ValueError(
                f"scores must have shape (n, j) with j <= {self.n_components_}, "
                f"got {np.shape(scores)}"
            )
        j = s.shape[1]
        c = self.components_[:j].reshape(j, self.n_vertices_ * len(FEATURES))
        shapes = (self.mean_ * self.weight_).ravel() + s @ c
        shapes = shapes.reshape(len(s), self.n_vertices_, -1) / self.weight_
        return shapes[0] if one else shapes

    def reconstruct(self, X, n_modes: int | None = None) -> np.ndarray:
        """Each shape of X (n, v, 4) rebuilt from its first ``n_modes`` scores (all kept modes by
        default; 0 gives the mean shape): ndarray (n, v, 4) in mm."""
        check_is_fitted(self, "components_")
        n_modes = self.n_components_ if n_modes is None else int(n_modes)
        if not 0 <= n_modes <= self.n_components_:
            raise ValueError(f"n_modes={n_modes} must be between 0 and {self.n_components_}")
        return self.inverse_transform(self.transform(X)[:, :n_modes])

    def generate(self, weights_sd) -> np.ndarray:
        """Shapes from mode weights in standard deviations.

        Parameters
        ----------
        weights_sd : array of shape (j,) or (m, j), j <= n_components
            Weight of each of the first j modes in standard deviations (score
            ``c * sqrt(explained_variance_)``). A weight beyond +-3 sd warns (``UserWarning``):
            such a shape is outside 99.7 % of the cohort and may be implausible.

        Returns
        -------
        ndarray of shape (n_vertices, 4) or (m, n_vertices, 4), mm.
        """
        check_is_fitted(self, "components_")
        w = np.asarray(weights_sd, dtype=np.float64)
        if w.ndim not in (1, 2) or w.shape[-1] > self.n_components_:
            raise ValueError(
                f"weights_sd must have shape (j,) or (m, j) with j <= "
                f"{self.n_components_}, got {w.shape}"
            )
        if not np.isfinite(w).all():
            raise ValueError("weights_sd contains NaN or infinite values")
        if w.size and np.abs(w).max() > _SD_WARN:
            flat = np.abs(np.atleast_2d(w))
            mode = int(np.unravel_index(np.argmax(flat), flat.shape)[1]) + 1
            warnings.warn(
                f"mode weights beyond +-{_SD_WARN:g} standard deviations (largest "
                f"{flat.max():.2f} sd, mode {mode}): the shape may be implausible; "
                "check it with ssm_lib.shape.generate.check_plausible",
                UserWarning,
                stacklevel=2,
            )
        scores = w * np.sqrt(self.explained_variance_[: w.shape[-1]])
        return self.inverse_transform(scores)

    def project(self, X) -> Projection:
        """Place shapes (n, v, 4) in the cohort: scores, z-scores per mode, Mahalanobis distance
        and the residual the model cannot describe (see :class:`Projection`). Modes of zero
        variance give infinite z-scores."""
        x = self._check(X)
        s = self.transform(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = s / np.sqrt(self.explained_variance_)
        resid = point_distance(self.inverse_transform(s), x).mean(axis=1)
        return Projection(s, z, np.sqrt(np.sum(z**2, axis=1)), resid)

    # ------------------------------------------------------------------ storage
    def to_dataset(
        self,
        sample_ids: Sequence[str],
        xi=None,
        eta=None,
        grid_faces=None,
        attrs: Mapping[str, Any] | None = None,
    ) -> xr.Dataset:
        """The learned arrays as an xarray Dataset (the ``model`` registry entry).

        Parameters
        ----------
        sample_ids : sequence of str, length n_samples_
            Training sample ids (the rows of ``scores``).
        xi, eta : ndarray of shape (n_vertices,), optional
            The grid coordinates of the vertices.
        grid_faces : int ndarray of shape (n_face, 3), optional
            The grid's triangulation.
        attrs : dict, optional
            More attributes (provenance); non-scalars become JSON strings.

        Returns
        -------
        xarray.Dataset
            coords ``mode`` (1..k), ``sample``, ``vertex``, ``feature`` (x, y, z, gsdf), optional
            ``xi(vertex)``, ``eta(vertex)``; vars ``mean(vertex, feature)`` mm,
            ``components(mode, vertex, feature)`` (weighted space), ``explained_variance(mode)``
            mm^2, ``explained_variance_ratio(mode)``, ``singular_values(mode)``,
            ``scores(sample, mode)`` mm, ``feature_weight(feature)``, optional
            ``grid_faces(face, corner)`` int32; attrs ``gsdf_weight``, ``n_samples``,
            ``svd_solver``, ``svd_solver_used``, ``random_state`` (-1 for None), ``convention``.
        """
        check_is_fitted(self, "components_")
        ids = [str(s) for s in sample_ids]
        if len(ids) != self.n_samples_:
            raise ValueError(f"{len(ids)} sample ids for a model of {self.n_samples_} samples")
        k, v = self.n_components_, self.n_vertices_
        coords: dict[str, Any] = {
            "mode": (
                "mode",
                np.arange(1, k + 1),
                {"long_name": "mode of variation (1 = most variance)"},
            ),
            "sample": ("sample", np.array(ids, dtype=object), {"long_name": "sample id"}),
            "vertex": ("vertex", np.arange(v)),
            "feature": ("feature", np.array(FEATURES, dtype=object)),
        }
        for name, val in (("xi", xi), ("eta", eta)):
            if val is not None:
                arr = np.asarray(val, dtype=np.float64)
                if arr.shape != (v,):
                    raise ValueError(f"{name} has shape {arr.shape}, expected ({v},)")
                coords[name] = (
                    "vertex",
                    arr,
                    {"long_name": f"{name} of the grid vertex", "units": "1"},
                )
        data = {
            "mean": (("vertex", "feature"), self.mean_, {"long_name": "mean shape", "units": "mm"}),
            "components": (
                ("mode", "vertex", "feature"),
                self.components_,
                {
                    "long_name": "modes of variation (orthonormal in the weighted space; "
                    "see the convention attribute)",
                    "units": "1",
                },
            ),
            "explained_variance": (
                ("mode",),
                self.explained_variance_,
                {"long_name": "variance of the scores along each mode", "units": "mm2"},
            ),
            "explained_variance_ratio": (
                ("mode",),
                self.explained_variance_ratio_,
                {"long_name": "fraction of the total variance", "units": "1"},
            ),
            "singular_values": (
                ("mode",),
                self.singular_values_,
                {"long_name": "singular values of the centred weighted data", "units": "mm"},
            ),
            "scores": (
                ("sample", "mode"),
                self.scores_,
                {"long_name": "training scores", "units": "mm"},
            ),
            "feature_weight": (
                ("feature",),
                self.feature_weight_,
                {"long_name": "weight of each feature of the parent rows in the PCA", "units": "1"},
            ),
        }
        if int(self.vessel_points):
            data["weight"] = (
                ("vertex", "feature"),
                self.weight_,
                {"long_name": "weight of each (row, feature) in the PCA", "units": "1"},
            )
        if grid_faces is not None:
            gf = np.asarray(grid_faces)
            if gf.ndim != 2 or gf.shape[1] != 3 or (gf.size and (gf.min() < 0 or gf.max() >= v)):
                raise ValueError(f"grid_faces must be (n_face, 3) indices into {v} vertices")
            data["grid_faces"] = (
                ("face", "corner"),
                gf.astype(np.int32),
                {"long_name": "triangulation of the grid (0-based vertex indices)", "units": "1"},
            )
        rs = self.random_state
        out_attrs: dict[str, Any] = {
            "gsdf_weight": float(self.gsdf_weight),
            "vessel_points": int(self.vessel_points),
            "vessel_weight": float(self.vessel_weight),
            "radius_weight": float(self.radius_weight),
            "n_samples": int(self.n_samples_),
            "svd_solver": str(self.svd_solver),
            "svd_solver_used": str(self.svd_solver_),
            "random_state": int(rs) if isinstance(rs, (int, np.integer)) else -1,
            "convention": CONVENTION,
        }
        for key, val in (attrs or {}).items():
            if isinstance(val, (str, int, float, np.integer, np.floating)) and not isinstance(
                val, bool
            ):
                out_attrs[key] = val
            else:
                out_attrs[key] = _json(val)
        return xr.Dataset(data, coords=coords, attrs=out_attrs)

    @classmethod
    def from_dataset(cls, ds: xr.Dataset) -> ShapeModel:
        """A fitted model from a Dataset made by :meth:`to_dataset` (e.g. read from the
        registry): transforms, reconstructions and generation are identical."""
        need = [
            "mean",
            "components",
            "explained_variance",
            "explained_variance_ratio",
            "singular_values",
            "scores",
            "feature_weight",
        ]
        missing = [n for n in need if n not in ds]
        if missing:
            raise ValueError(f"the dataset is not a shape model: it lacks {missing}")
        feats = [str(f) for f in ds["feature"].values]
        if feats != list(FEATURES):
            raise ValueError(f"model features are {feats}, expected {list(FEATURES)}")
        fw = ds["feature_weight"].transpose("feature").values.astype(np.float64)
        rs = int(ds.attrs.get("random_state", 0))
        model = cls(
            n_components=int(ds.sizes["mode"]),
            gsdf_weight=float(fw[3]),
            svd_solver=str(ds.attrs.get("svd_solver", "auto")),
            random_state=None if rs < 0 else rs,
            vessel_points=int(ds.attrs.get("vessel_points", 0)),
            vessel_weight=float(ds.attrs.get("vessel_weight", 1.0)),
            radius_weight=float(ds.attrs.get("radius_weight", 1.0)),
        )
        model.feature_weight_ = fw
        model.weight_ = (
            ds["weight"].transpose("vertex", "feature").values.astype(np.float64)
            if "weight" in ds
            else np.broadcast_to(fw, (int(ds.sizes["vertex"]), 4)).copy()
        )
        model.mean_ = ds["mean"].transpose("vertex", "feature").values.astype(np.float64)
        model.components_ = np.ascontiguousarray(
            ds["components"].transpose("mode", "vertex", "feature").values.astype(np.float64)
        )
        model.explained_variance_ = ds["explained_variance"].values.astype(np.float64)
        model.explained_variance_ratio_ = ds["explained_variance_ratio"].values.astype(np.float64)
        model.singular_values_ = ds["singular_values"].values.astype(np.float64)
        model.scores_ = ds["scores"].transpose("sample", "mode").values.astype(np.float64)
        model.n_samples_ = int(ds.sizes["sample"])
        model.n_vertices_ = int(ds.sizes["vertex"])
        model.n_components_ = int(ds.sizes["mode"])
        model.svd_solver_ = str(ds.attrs.get("svd_solver_used", ds.attrs.get("svd_solver", "")))
        return model


def _generate_quiet(model: ShapeModel, w: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return model.generate(w)
