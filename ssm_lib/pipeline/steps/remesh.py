"""Stage 07, remesh: every sample on the common (xi, eta) grid (:mod:`ssm_lib.geometry.remesh`), as the dense dataset."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import xarray as xr

from ssm_lib.errors import SampleError
from ssm_lib.geometry.remesh import (
    DEFAULT_FIELDS,
    cohort_landmarks,
    grid,
    ostium_landmarks,
    remesh,
    warp_to_landmarks,
)
from ssm_lib.io.dataset import dense_to_dataset

#: values of the remesh stage's ``landmarks`` parameter
LANDMARKS = ("ostia", "none")


def remeshed_dataset(
    values: Mapping[str, np.ndarray] | np.ndarray,
    n_xi: int,
    n_eta: int,
    fields: Sequence[str] = DEFAULT_FIELDS,
    max_distance: Mapping[str, float] | None = None,
    attrs: Mapping[str, Any] | None = None,
    sample_ids: Sequence[str] | None = None,
) -> xr.Dataset:
    """The remeshed cohort as ``shape(sample, vertex, feature)`` (via
    :func:`ssm_lib.io.dataset.dense_to_dataset`).

    Parameters
    ----------
    values : dict of sample id -> ndarray of shape (n_xi * n_eta, n_fields)
        Each sample's :attr:`RemeshResult.values` (x, y, z, gsdf in mm); dict order is the
        sample order. Or the cohort already stacked, ``(n_samples, n_xi * n_eta, n_fields)``
        with ``sample_ids`` (an ndarray, or a dask array that stays lazy): then used as it is,
        not copied.
    n_xi, n_eta : int
        The grid they were remeshed on.
    fields : sequence of str
        Feature names, default x, y, z, gsdf.
    max_distance : dict of sample id -> float, optional
        Each sample's largest distance (mm) to its parent surface, stored as
        ``max_surface_distance(sample)``.
    attrs : dict, optional
        More attributes (provenance); non-scalars become JSON strings.

    Returns
    -------
    xarray.Dataset
        ``shape(sample, vertex, feature)``, coords ``xi(vertex)``, ``eta(vertex)``,
        ``grid_faces(face, corner)``, attrs ``n_xi``, ``n_eta`` and ``vertex_order``.
    """
    g = grid(n_xi, n_eta)
    stacked = not isinstance(values, Mapping)
    ids = [str(s) for s in (sample_ids or () if stacked else values)]
    arrays = values if stacked else [np.asarray(values[s], dtype=np.float64) for s in values]
    if len(arrays) != len(ids):
        raise ValueError(f"{len(arrays)} samples' values for {len(ids)} sample ids")
    for sid, a in zip(ids, arrays, strict=True):  # an array's rows are views: nothing copied
        if a.shape != (len(g.xi), len(fields)):
            raise ValueError(
                f"sample {sid!r}: values have shape {a.shape}, expected "
                f"({len(g.xi)}, {len(fields)}) for a {n_xi} x {n_eta} grid and "
                f"fields {list(fields)}"
            )
    if stacked:  # as it is: dense_to_dataset keeps a dask array (CohortRows.rows) lazy
        shape = values
    else:
        shape = np.stack(arrays) if arrays else np.zeros((0, len(g.xi), len(fields)))
    all_attrs = {
        "n_xi": g.n_xi,
        "n_eta": g.n_eta,
        "vertex_order": "eta-major: vertex = j * n_xi + k, xi = -pi + 2 pi k / n_xi, "
        "eta = j / (n_eta - 1)",
    }
    all_attrs.update(attrs or {})
    ds = dense_to_dataset(
        shape, ids, fields, coords={"xi": g.xi, "eta": g.eta}, grid_faces=g.faces, attrs=all_attrs
    )
    if max_distance is not None:
        ds["max_surface_distance"] = (
            ("sample",),
            np.array([float(max_distance[s]) for s in ids]),
            {
                "long_name": "largest distance of a remeshed point to its parent surface",
                "units": "mm",
            },
        )
    return ds


def sample_landmarks(
    meshes: Mapping[str, Any], landmarks: str
) -> tuple[dict, tuple[float, float, float] | None, dict[str, str]]:
    """Stage 07's ostium landmarks: ``(own, target, failed)``.

    With ``landmarks = "ostia"``, ``own`` is each sample's (xi centre, lowest eta, highest
    eta) of its ostia (:func:`ssm_lib.geometry.remesh.ostium_landmarks`) and ``target`` the
    cohort's mean of them; a sample with no ostium goes into ``failed`` with its reason and the
    others go on. With ``"none"`` (the thesis's map) there are none: ``({}, None, {})``.
    """
    check_landmarks(landmarks)
    own, failed = {}, {}
    if landmarks == "ostia":
        for s, m in meshes.items():
            try:
                own[s] = ostium_landmarks(m, s)
            except SampleError as exc:
                failed[s] = str(exc)
    return own, (cohort_landmarks(own) if own else None), failed


def check_landmarks(landmarks: str) -> None:
    """Refuse a ``landmarks`` parameter that is neither ``ostia`` nor ``none``."""
    if landmarks not in LANDMARKS:
        raise ValueError(
            f"[remesh] landmarks={landmarks!r}: write ostia (each sample's ostia "
            "moved to the cohort's mean place) or none (the thesis's map)"
        )


def _gsdf_mesh(sample: str, inputs):
    from ssm_lib.io.dataset import dataset_to_meshes

    return dataset_to_meshes(inputs.load("gsdf"))[sample]


def landmarks_task(sample: str, inputs, _arg=None):
    """Stage 07's first pass for one sample, in a worker that reads its gsdf part: its ostium
    landmarks (:func:`ssm_lib.geometry.remesh.ostium_landmarks`)."""
    return ostium_landmarks(_gsdf_mesh(sample, inputs), sample)


def remesh_task(sample: str, inputs, arg):
    """Stage 07 for one sample, in a worker that reads its gsdf part: ``arg`` = (n_xi, n_eta,
    the cohort's landmarks or None) -> :class:`Remeshed`, what the stage's entry keeps of the
    :class:`~ssm_lib.geometry.remesh.RemeshResult` (:func:`remesh_job`). The kernel holds one of
    these per sample until it writes the entry, so not the nodes' triangles and weights, which
    would double it."""
    n_xi, n_eta, target = arg
    res = remesh_job((sample, _gsdf_mesh(sample, inputs), n_xi, n_eta, target))
    return Remeshed(res.values, res.max_distance)


class Remeshed(NamedTuple):
    """One sample on the grid as the kernel receives it: ``values`` (n_grid, n_fields) and
    ``max_distance`` (mm), as in :class:`~ssm_lib.geometry.remesh.RemeshResult`."""

    values: np.ndarray
    max_distance: float


def landmarks_table(
    own: Mapping[str, tuple[float, float, float]], target: tuple[float, float, float] | None
):
    """Each sample's landmarks beside the cohort's (a DataFrame; empty with no landmarks)."""
    import pandas as pd

    table = pd.DataFrame(own, index=["xi centre", "eta lowest", "eta highest"]).T
    if target is not None:
        table = table.assign(
            **{"cohort xi": target[0], "cohort lo": target[1], "cohort hi": target[2]}
        )
    return table


def remesh_jobs(
    meshes: Mapping[str, Any],
    n_xi: int,
    n_eta: int,
    target: tuple[float, float, float] | None,
    failed: Mapping[str, str] | None = None,
) -> dict:
    """Stage 07's job per sample that has not ``failed``: ``{sample: (sample, mesh, n_xi,
    n_eta, target)}`` (:func:`remesh_job`)."""
    return {s: (s, m, n_xi, n_eta, target) for s, m in meshes.items() if s not in (failed or {})}


def remesh_job(job):
    """One sample of stage 07: (sample, parent with xi, eta, gsdf, n_xi, n_eta, target
    landmarks or None) -> RemeshResult."""
    sid, mesh, n_xi, n_eta, target = job
    if target is not None:
        mesh = warp_to_landmarks(mesh, ostium_landmarks(mesh, sid), target)
    return remesh(mesh, n_xi, n_eta, sample=sid)


class CohortRows:
    """The remeshed cohort gathered as it arrives, spooled to disk: each sample's values are
    written by :meth:`put` (the ``keep`` of :meth:`StageContext.map_parts`) to its row of one
    unnamed temporary file ``(n_samples, n_xi * n_eta, n_fields)`` float64, and :meth:`rows`
    reads them back lazily, one sample at a time, as the entry is written. The kernel so holds
    one sample's values at a time, never the cohort: its memory does not grow with the cohort
    (stage 08 streams the same way). The file goes when the object is closed or collected (it
    has no name to leave behind, even if the kernel dies)."""

    def __init__(
        self, samples: Sequence[str], n_xi: int, n_eta: int, n_fields: int = 4, folder=None
    ):
        import tempfile

        self.row = {str(s): i for i, s in enumerate(samples)}
        self.row_shape = (n_xi * n_eta, n_fields)
        self._bytes = 8 * n_xi * n_eta * n_fields
        # owned by the object: closed by close() or when it is collected
        self._file = tempfile.TemporaryFile(prefix="ssm-remesh-", dir=folder)  # noqa: SIM115
        self._put: set[str] = set()

    def put(self, sample: str, result: Remeshed) -> float:
        """Write ``result.values`` to ``sample``'s row; keep its ``max_distance``."""
        import os

        values = np.ascontiguousarray(result.values, dtype=np.float64)
        if values.shape != self.row_shape:
            raise ValueError(
                f"[remesh] {sample}: values of shape {values.shape}, expected "
                f"{self.row_shape}: the workers ran another grid; rerun the stage"
            )
        at = self.row[str(sample)] * self._bytes
        if os.pwrite(self._file.fileno(), memoryview(values).cast("B"), at) != self._bytes:
            raise OSError(f"[remesh] {sample}: could not spool its values (disk full?)")
        self._put.add(str(sample))
        return float(result.max_distance)

    def sample(self, sample: str) -> np.ndarray:
        """``sample``'s values as :meth:`put` wrote them, read from the file: a new array."""
        import os

        if str(sample) not in self._put:
            raise KeyError(f"[remesh] {sample}: no values were kept for it")
        out = np.empty(self.row_shape)
        got = os.preadv(
            self._file.fileno(), [memoryview(out).cast("B")], self.row[sample] * self._bytes
        )
        if got != self._bytes:
            raise OSError(f"[remesh] {sample}: its spooled values are cut short")
        return out

    def rows(self, samples: Sequence[str]):
        """The values of ``samples`` (each one :meth:`put`), in that order, as a dask array
        ``(len(samples), n_xi * n_eta, n_fields)`` of one chunk per sample, read from the
        file when computed (in the thread that computes it: ``ctx.write`` writes it chunk by
        chunk)."""
        import uuid

        import dask.array as da

        ids = [str(s) for s in samples]
        missing = [s for s in ids if s not in self._put]
        if missing:
            raise KeyError(f"[remesh] no values were kept for {missing}")

        def block(block_info=None):
            return self.sample(ids[block_info[None]["chunk-location"][0]])[None]

        return da.map_blocks(
            block,
            chunks=((1,) * len(ids), (self.row_shape[0],), (self.row_shape[1],)),
            dtype=np.float64,
            meta=np.empty((0, 0, 0)),
            name=f"remeshed-{uuid.uuid4().hex}",
        )

    def close(self) -> None:
        """Remove the file (the rows can no longer be read)."""
        self._file.close()


def remesh_datasets(
    rows: CohortRows, max_distance: Mapping[str, float], n_xi: int, n_eta: int, parameters: Mapping
) -> dict:
    """``{"data": the remeshed cohort}`` from stage 07's results: the samples of
    ``max_distance`` (``{sample: largest distance to the parent}``, the results kept by
    :meth:`CohortRows.put`) with their rows of ``rows``, and the parameters."""
    samples = [str(s) for s in max_distance]
    return {
        "data": remeshed_dataset(
            rows.rows(samples),
            n_xi,
            n_eta,
            max_distance=max_distance,
            attrs={"parameters": dict(parameters)},
            sample_ids=samples,
        )
    }
