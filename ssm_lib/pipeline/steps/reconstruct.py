"""Stage 10, reconstruct: every sample from its first n modes, with its errors (:mod:`ssm_lib.shape.evaluation`), as the stage's dataset."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.shape.evaluation import reconstruction_errors
from ssm_lib.shape.model import ShapeModel


def kept_mode_counts(keep_shapes: str, n_components: int) -> list[int]:
    """The mode counts whose reconstructed shapes stage 10 stores: the comma-separated counts of
    ``keep_shapes`` (``"1,2,3,5,10"``) and ``n_components`` (all modes), sorted, without
    repeats; a count above ``n_components`` is dropped."""
    try:
        counts = {int(k) for k in keep_shapes.split(",") if k.strip()}
    except ValueError:
        raise ValueError(
            f"[reconstruct] keep_shapes={keep_shapes!r}: write mode counts "
            "separated by commas, e.g. 1,2,3,5,10"
        ) from None
    if any(k < 0 for k in counts):
        raise ValueError(
            f"[reconstruct] keep_shapes={keep_shapes!r}: a mode count is 0 (the mean shape) or more"
        )
    return sorted({k for k in counts if k <= n_components} | {int(n_components)})


def reconstruction_dataset(
    model: ShapeModel, dense, keep: Sequence[int], shapes=None
) -> xr.Dataset:
    """Stage 10: :func:`reconstruction_errors` for n = 0 .. all modes, and the reconstructed
    shapes for the mode counts in ``keep`` as ``reconstruction(sample, kept_modes, vertex,
    feature)`` (mm, the parent grid). ``dense`` is :class:`ssm_lib.io.dataset.Dense` (the
    aligned cohort); for a whole-aorta model ``shapes`` are the model's
    (:func:`ssm_lib.pipeline.steps.pca.shapes_of_model`), and the vessels' rows rebuilt go to
    ``vessel_reconstruction(sample, kept_modes, vessel_row, feature)`` (x, y, z, radius)."""
    X = dense.shape if shapes is None else shapes.X
    ids = dense.sample_ids if shapes is None else shapes.sample_ids
    errors = reconstruction_errors(
        model, X, dense.grid_faces, list(range(model.n_components_ + 1)), ids
    )
    keep = [k for k in keep if 0 <= k <= model.n_components_]
    rebuilt = np.stack([model.reconstruct(X, k) for k in keep], axis=1)
    npar = model.n_parent_
    errors["reconstruction"] = (
        ("sample", "kept_modes", "vertex", "feature"),
        rebuilt[:, :, :npar],
        {"units": "mm", "long_name": "shape rebuilt from its first kept_modes modes"},
    )
    if npar < X.shape[1]:
        errors["vessel_reconstruction"] = (
            ("sample", "kept_modes", "vessel_row", "feature"),
            rebuilt[:, :, npar:],
            {"units": "mm", "long_name": "head vessels rebuilt (x, y, z, radius)"},
        )
    errors = errors.assign_coords(
        kept_modes=("kept_modes", np.asarray(keep, dtype=np.int64)),
        feature=("feature", list(dense.features)),
    )
    errors.attrs["title"] = "reconstruction of every sample from its first n modes (stage 10)"
    return errors
