"""Generalized Procrustes alignment of the remeshed cohort: rotation and translation, no scaling.

Stage 08, as in the thesis: every shape is centred, then rotated onto the current mean with
``scipy.linalg.orthogonal_procrustes`` (restricted to proper rotations, det = +1: a reflection would
turn a left-sided arch into a right-sided one), the mean is recomputed, and this repeats until the
Procrustes distance between successive means is below ``tol``. The first mean is one of the
shapes, chosen by ``random_state``, so the result is deterministic. Shapes keep their size (mm).
The GSDF is a distance along the surface: it rides along with its vertex, unrotated.

Convention (row vectors): ``aligned[i] = shapes[i] @ rotations[i] + translations[i]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import orthogonal_procrustes
from sklearn.utils import check_random_state

__all__ = [
    "GPAResult",
    "align_dense",
    "apply_alignment",
    "generalized_procrustes",
    "procrustes_distance",
    "proper_rotation",
]


@dataclass
class GPAResult:
    """Result of :func:`generalized_procrustes`.

    Attributes
    ----------
    aligned : ndarray of shape (n_samples, n_vertices, 3), or None
        The aligned shapes (mm), each centred at the origin (None when not asked for).
    rotations : ndarray of shape (n_samples, 3, 3)
        Proper rotations (det +1) acting on row vectors: ``aligned[i] = shapes[i] @ R[i] + t[i]``.
    translations : ndarray of shape (n_samples, 3)
        ``t[i] = -centroid(shapes[i]) @ R[i]`` (mm).
    mean : ndarray of shape (n_vertices, 3)
        The mean of ``aligned`` (mm).
    reference : int
        Index of the shape used as the first mean.
    n_iter : int
        Number of align-then-average iterations done.
    distances : list of float
        Procrustes distance (dimensionless, see :func:`procrustes_distance`) between the mean of
        each iteration and the one before.
    converged : bool
        Whether the last distance is below ``tol``.
    """

    aligned: np.ndarray | None
    rotations: np.ndarray
    translations: np.ndarray
    mean: np.ndarray
    reference: int
    n_iter: int
    distances: list[float] = field(default_factory=list)
    converged: bool = True


def proper_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R (3, 3), det +1, minimising ``||a @ R - b||_F`` for centred point sets a, b
    of shape (n, 3): ``scipy.linalg.orthogonal_procrustes``, with the reflection it may return
    replaced by the best proper rotation (Kabsch: flip the singular vector of the smallest
    singular value)."""
    r, _ = orthogonal_procrustes(a, b)
    if np.linalg.det(r) < 0:
        u, _, vt = np.linalg.svd(a.T @ b)
        u[:, -1] *= -1
        r = u @ vt
    return r


def procrustes_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Full Procrustes distance between two configurations of shape (n, 3) (dimensionless).

    Both are centred and scaled to unit Frobenius norm; the distance is
    ``min over rotations R and scales s of ||a' - s b' R||_F``, in [0, 1] (Dryden and Mardia).
    It ignores position, orientation and size, so a tolerance on it means the same for any
    cohort (1e-5 is a relative RMS change of 1e-5 of the shape's size, about 0.5 um on an aorta).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0 if na == nb else 1.0
    a, b = a / na, b / nb
    r = proper_rotation(b, a)
    bb = b @ r
    s = float(np.sum(a * bb))
    return float(np.linalg.norm(a - s * bb))


def generalized_procrustes(
    shapes,
    tol: float = 1e-5,
    max_iter: int = 100,
    random_state=0,
    return_aligned: bool = True,
) -> GPAResult:
    """Generalized Procrustes analysis with rotation and translation only.

    Parameters
    ----------
    shapes : ndarray of shape (n_samples, n_vertices, 3), or a sequence of (n_vertices, 3)
        Corresponding points (mm). An array may be a strided view (e.g. the x, y, z of a cohort
        array that also holds the GSDF): it is read, never copied whole. A sequence (anything
        with ``len`` and ``shapes[i]``) is read one sample at a time, once per iteration: a
        cohort that stays on disk (``return_aligned`` must then be False).
    tol : float
        Stop when the Procrustes distance (:func:`procrustes_distance`) between successive means
        is below this.
    max_iter : int
        At most this many iterations (a result that did not converge has ``converged=False``).
    random_state : int, numpy Generator/RandomState or None
        Picks the shape used as the first mean (the result's frame is that shape's).
    return_aligned : bool
        Also return the aligned shapes (one array the size of ``shapes``). False: ``aligned`` is
        None, and the memory used beyond ``shapes`` is one mean and one sample, whatever the
        cohort's size (apply the motions with :func:`apply_alignment`, or sample by sample).

    Returns
    -------
    GPAResult
    """
    if isinstance(shapes, np.ndarray) or not hasattr(shapes, "__getitem__"):
        shapes = np.asarray(shapes, dtype=np.float64)
        if shapes.ndim != 3 or shapes.shape[2] != 3:
            raise ValueError(
                f"shapes must have shape (n_samples, n_vertices, 3), got {shapes.shape}"
            )
    elif return_aligned:
        raise ValueError("a sequence of shapes is read one at a time: pass return_aligned=False")
    n = len(shapes)

    def sample(i: int) -> np.ndarray:
        return np.asarray(shapes[i], dtype=np.float64)

    first = sample(0) if n else np.zeros((0, 3))
    if n == 0 or first.ndim != 2 or first.shape[1] != 3 or len(first) < 3:
        raise ValueError(
            f"need at least one shape of at least 3 vertices (n_vertices, 3), got {n} shapes "
            f"of {first.shape}"
        )
    centroid = np.empty((n, 3))
    for i in range(n):  # sample by sample: no boolean array the size of the cohort
        xi = first if i == 0 else sample(i)
        if xi.shape != first.shape:
            raise ValueError(f"shape {i} has shape {xi.shape}, shape 0 {first.shape}")
        if not np.isfinite(xi).all():
            raise ValueError("shapes contain NaN or infinite coordinates")
        centroid[i] = xi.mean(axis=0)
    reference = int(check_random_state(random_state).randint(n))
    mean = sample(reference) - centroid[reference]
    rotations = np.tile(np.eye(3), (n, 1, 1))
    distances: list[float] = []
    converged = False
    n_iter = 0
    for n_iter in range(1, int(max_iter) + 1):  # noqa: B007  (the count is reported after)
        # Each shape centred, rotated onto the mean and summed, one at a time: the new mean
        # without an aligned copy of the cohort.
        total = np.zeros_like(mean)
        for i in range(n):
            xc = sample(i) - centroid[i]
            rotations[i] = proper_rotation(xc, mean)
            total += xc @ rotations[i]
        new_mean = total / n
        d = procrustes_distance(new_mean, mean)
        distances.append(d)
        mean = new_mean
        if d < tol:
            converged = True
            break
    translations = -np.einsum("ni,nij->nj", centroid, rotations)
    aligned = None
    if return_aligned:
        aligned = np.einsum("nvi,nij->nvj", shapes - centroid[:, None, :], rotations)
    return GPAResult(
        aligned, rotations, translations, mean, reference, n_iter, distances, converged
    )


def apply_alignment(
    dense: np.ndarray, rotations: np.ndarray, translations: np.ndarray
) -> np.ndarray:
    """Apply per-sample rigid motions to a dense cohort; other features ride along unchanged.

    Parameters
    ----------
    dense : ndarray of shape (n_samples, n_vertices, n_features)
        Features x, y, z (mm) first, then e.g. gsdf (mm), which is not changed.
    rotations : ndarray of shape (n_samples, 3, 3)
    translations : ndarray of shape (n_samples, 3)

    Returns
    -------
    ndarray of the same shape: ``xyz @ R[i] + t[i]`` and the other features copied.
    """
    dense = np.asarray(dense, dtype=np.float64)
    out = dense.copy()
    out[..., :3] = (
        np.einsum("nvi,nij->nvj", dense[..., :3], rotations) + np.asarray(translations)[:, None, :]
    )
    return out


def align_dense(
    dense: np.ndarray, tol: float = 1e-5, max_iter: int = 100, random_state=0
) -> tuple[np.ndarray, GPAResult]:
    """GPA on the x, y, z of a dense cohort (n_samples, n_vertices, n_features >= 3); returns the
    aligned dense array (GSDF and any other feature unrotated) and the :class:`GPAResult`."""
    dense = np.asarray(dense, dtype=np.float64)
    res = generalized_procrustes(
        dense[..., :3], tol=tol, max_iter=max_iter, random_state=random_state
    )
    out = dense.copy()
    out[..., :3] = res.aligned
    return out, res
