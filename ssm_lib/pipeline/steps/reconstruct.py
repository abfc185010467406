"""Stage 11, reconstruct: every sample from its first n modes, with its errors (:mod:`ssm_lib.shape.evaluation`), as the stage's dataset."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from ssm_lib.shape.evaluation import reconstruction_errors
from ssm_lib.shape.model import ShapeModel


def kept_mode_counts(keep_shapes: str, n_components: int) -> list[int]:
    """The mode counts whose reconstructed shapes stage 11 stores: the comma-separated counts of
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


def error_mode_counts(n_components: int, max_modes: int = 30) -> list[int]:
    """The mode counts stage 11 measures the errors at: 0 (the mean) to ``max_modes``, and all
    ``n_components`` (``max_modes`` <= 0: every count). On a cohort of 1,000 every count would
    be 1,000 reconstructions of each sample, each with its ostium contours."""
    top = n_components if max_modes <= 0 else min(int(max_modes), n_components)
    return sorted(set(range(top + 1)) | {int(n_components)})


#: the stored reconstructed shapes are rounded to 1 / DRAWN_STEPS mm
DRAWN_STEPS = 1024


def reconstruction_dataset(
    model: ShapeModel,
    dense,
    keep: Sequence[int],
    shapes=None,
    shape_samples: int = 0,
    max_modes: int = 30,
) -> xr.Dataset:
    """Stage 11: :func:`reconstruction_errors` at :func:`error_mode_counts` (0 .. ``max_modes``
    and all modes; every sample, float64),
    the mode counts ``keep`` to draw as the coordinate ``kept_modes``, and for the first
    ``shape_samples`` samples (``-1``: all; by default none) the reconstructed shapes for those
    counts as ``reconstruction(shape_sample, kept_modes, vertex, feature)`` (mm, the parent
    grid, float32 to 1 / :data:`DRAWN_STEPS` mm: they are drawn, never measured). A training
    sample's shape from its first n modes is the model's mean plus its first n scores times the
    modes, which is how the figures rebuild it from stage 09's entry, exactly, when it is not
    stored: stored, 16 samples' shapes were 6.8 MB of the 24-aorta demo's registry, each a
    copy of what the model already holds. ``dense`` is :class:`ssm_lib.io.dataset.Dense`
    (the aligned cohort); for a
    whole-aorta model ``shapes`` are the model's
    (:func:`ssm_lib.pipeline.steps.pca.shapes_of_model`), and the vessels' rows rebuilt go to
    ``vessel_reconstruction(shape_sample, kept_modes, vessel_row, feature)`` (x, y, z,
    radius)."""
    X = dense.shape if shapes is None else shapes.X
    ids = dense.sample_ids if shapes is None else shapes.sample_ids
    errors = reconstruction_errors(
        model, X, dense.grid_faces, error_mode_counts(model.n_components_, max_modes), ids
    )
    keep = [k for k in keep if 0 <= k <= model.n_components_]
    shown = len(X) if int(shape_samples) < 0 else min(int(shape_samples), len(X))
    errors = errors.assign_coords(kept_modes=("kept_modes", np.asarray(keep, dtype=np.int64)))
    if shown:
        rebuilt = np.stack([model.reconstruct(X[:shown], k) for k in keep], axis=1)
        # to 2**-10 mm (under a micrometre): what is drawn, in about two thirds of the stored
        # bytes (the float32 mantissa's last bits, noise to a picture, are zeros that compress)
        rebuilt = (np.round(rebuilt * DRAWN_STEPS) / DRAWN_STEPS).astype(np.float32)
        npar = model.n_parent_
        errors["reconstruction"] = (
            ("shape_sample", "kept_modes", "vertex", "feature"),
            rebuilt[:, :, :npar],
            {"units": "mm", "long_name": "shape rebuilt from its first kept_modes modes"},
        )
        if npar < X.shape[1]:
            errors["vessel_reconstruction"] = (
                ("shape_sample", "kept_modes", "vessel_row", "feature"),
                rebuilt[:, :, npar:],
                {"units": "mm", "long_name": "head vessels rebuilt (x, y, z, radius)"},
            )
        errors = errors.assign_coords(
            feature=("feature", list(dense.features)),
            shape_sample=("shape_sample", [str(s) for s in list(ids)[:shown]]),
        )
    errors.attrs["title"] = "reconstruction of every sample from its first n modes (stage 11)"
    return errors


def whole_fidelity_jobs(model, shapes, model_ds, aligned_ds) -> dict:
    """{sample: the argument of :func:`whole_fidelity_task`}: its shape from all the model's
    modes, the grid and vessel layout, and its GPA rotation and translation (the kernel
    holds these: the cohort on the common grid). The input meshes and the scale factors are
    read by the workers, each its own sample's."""
    import json

    layout = {
        "faces": model_ds["grid_faces"].values,
        "n_xi": int(model_ds.attrs["n_xi"]),
        "npar": model.n_parent_,
        "slots": json.loads(model_ds.attrs.get("vessel_slots", "[]")),
        "k": int(model_ds.attrs.get("vessel_k", 0)),
    }
    rebuilt = model.reconstruct(shapes.X)
    al = {str(s): i for i, s in enumerate(aligned_ds["sample"].values)}
    return {
        sid: {
            **layout,
            "values": rebuilt[i],
            "rotation": aligned_ds["rotation"].values[al[sid]],
            "translation": aligned_ds["translation"].values[al[sid]],
        }
        for i, sid in enumerate(shapes.sample_ids)
    }


def whole_fidelity_task(sample: str, inputs, job: dict) -> tuple[float, float, float, list]:
    """One sample of :func:`whole_fidelity`, in a worker that reads the sample's input mesh
    (stage 00) and scale factor and origin (stage 04) from its parts: (surface mean, p95,
    max, the Hausdorff distance per slot), mm."""
    from ssm_lib.geometry.mesh import keep_component_containing
    from ssm_lib.geometry.whole import cut_beyond, end_planes, surface_distance
    from ssm_lib.io.dataset import dataset_to_meshes
    from ssm_lib.shape.generate import ostium_hausdorff, vessel_tubes, whole_mesh

    values, faces, npar = job["values"], job["faces"], job["npar"]
    whole = whole_mesh(values, faces, job["n_xi"], npar, job["slots"], job["k"])
    scale = inputs.load("scale")
    f = float(scale["scale_factor"].values[0])
    o = scale["scale_origin"].values[0]
    src = dataset_to_meshes(inputs.load("cohort"))[sample]
    src.points = (o + f * (np.asarray(src.points) - o)) @ job["rotation"] + job["translation"]
    tubes = vessel_tubes(values, npar, job["slots"], job["k"])
    planes, widths = end_planes(values[:npar, :3], job["n_xi"], tubes)
    # the input cut to the model's ends: each vessel with all of itself that runs on past
    # its end, then only the piece with the parent
    cut = cut_beyond(src, planes[:2], widths[:2])  # the parent's two ends
    cut = cut_beyond(cut, planes[2:], widths[2:], pieces=True)
    cut = keep_component_containing(cut, values[npar // 2, :3])
    d = surface_distance(cut, whole)
    hd = ostium_hausdorff(whole, values[:npar], faces, tubes)
    return float(d.mean()), float(np.percentile(d, 95)), float(d.max()), list(map(float, hd))


def whole_fidelity(
    sample_ids: Sequence[str], slots: Sequence[str], rows: dict, failed: dict
) -> xr.Dataset:
    """How faithful the whole-aorta surfaces are, per training sample: its surface from all the
    model's modes (:func:`ssm_lib.shape.generate.whole_mesh`) against its own opened input mesh
    of stage 00, brought into the model's frame (the scale stage's factor about its origin,
    then the GPA rotation and translation) and cut to the same ends
    (:func:`ssm_lib.geometry.whole.cut_beyond`; its piece with the parent,
    :func:`~ssm_lib.geometry.mesh.keep_component_containing`). ``rows``: {sample: the result
    of :func:`whole_fidelity_task`}, computed on the workers (``StageContext.map_parts`` over
    :func:`whole_fidelity_jobs`); a sample in ``failed`` is NaN, its error in the attrs.

    - ``surface_mean``, ``surface_p95``, ``surface_max`` (mm): the symmetric surface distance
      (every vertex of each surface to the other);
    - ``ostium_hausdorff(sample, slot)`` (mm): Hausdorff distance between where each tube leaves
      the parent (the seam of the whole surface) and the model's GSDF zero contour near it (for
      an ostium two tubes share, both their seams together against its contour).
    """
    import json

    nan = (np.nan, np.nan, np.nan, [np.nan] * len(slots))
    got = [rows.get(s, nan) for s in sample_ids]
    surf = np.array([r[:3] for r in got], dtype=float).reshape(len(sample_ids), 3)
    hd = np.array([r[3] for r in got], dtype=float).reshape(len(sample_ids), len(slots))
    longs = (
        "mean symmetric distance of the whole surface to its input",
        "95th percentile of that distance",
        "largest distance",
    )
    names = ("surface_mean", "surface_p95", "surface_max")
    return xr.Dataset(
        {
            **{
                n: ("sample", surf[:, j], {"units": "mm", "long_name": long})
                for j, (n, long) in enumerate(zip(names, longs, strict=True))
            },
            "ostium_hausdorff": (
                ("sample", "slot"),
                hd,
                {
                    "units": "mm",
                    "long_name": "Hausdorff distance of the tube's seam to the GSDF zero contour",
                },
            ),
        },
        coords={
            "sample": np.array(list(sample_ids), dtype=object),
            "slot": np.array(list(slots), dtype=object),
        },
        attrs={
            "title": "whole-aorta surfaces from all modes against their inputs (stage 11)",
            "failed": json.dumps({str(k): str(v) for k, v in failed.items()}, sort_keys=True),
        },
    )
