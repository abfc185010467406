"""Stage 12, generate: shapes along the first modes written as VTP files (:mod:`ssm_lib.shape.generate`), as the stage's dataset."""

from __future__ import annotations

import numpy as np

from ssm_lib.geometry.mesh import save_mesh
from ssm_lib.shape.generate import generate_shapes


def sd_weights(sd_values: str) -> list[float]:
    """The mode weights of stage 12 in standard deviations, in the order given: the
    comma-separated numbers of ``sd_values`` (``"-2,-1,0,1,2"``)."""
    try:
        sds = [float(v) for v in sd_values.split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"[generate] sd_values={sd_values!r}: write weights in standard "
            "deviations separated by commas, e.g. -2,-1,0,1,2"
        ) from None
    if not sds:
        raise ValueError(f"[generate] sd_values={sd_values!r}: give at least one weight")
    return sds


def generate_along_modes(model, model_ds, n_modes: int, sds, out_dir) -> list[dict]:
    """Shapes along each of the first ``n_modes`` modes at each weight in ``sds`` (standard
    deviations; all other weights 0), written to ``out_dir/shapes/<name>.vtp`` (with the point
    field ``gsdf``) and ``<name>_ostia.vtp`` (the GSDF zero level set as polylines); for a
    whole-aorta model also ``<name>_whole.vtp``, the parent with its head vessels as one
    labelled surface. Returns one record per shape: name, mode, sd, files, the number of contour
    lines and the problems found by :func:`check_plausible` (and, for the whole surface, by
    :func:`ssm_lib.shape.generate.whole_problems`)."""
    from pathlib import Path

    n_xi, n_eta = int(model_ds.attrs["n_xi"]), int(model_ds.attrs["n_eta"])
    faces = model_ds["grid_faces"].values if "grid_faces" in model_ds else None
    folder = Path(out_dir) / "shapes"
    folder.mkdir(parents=True, exist_ok=True)
    weights, names = [], []
    for m in range(n_modes):
        for sd in sds:
            w = np.zeros(n_modes)
            w[m] = sd
            weights.append(w)
            names.append(f"pc{m + 1}_{sd:+.1f}sd".replace(".", "p"))
    import json

    from ssm_lib.geometry.remesh import grid
    from ssm_lib.shape.generate import whole_mesh, whole_problems

    out = []
    first: dict[bytes, tuple[str, list[str]]] = {}  # weights -> the shape written for them
    slots = json.loads(model_ds.attrs.get("vessel_slots", "[]"))
    k = int(model_ds.attrs.get("vessel_k", 0))
    faces = grid(n_xi, n_eta).faces if faces is None else faces
    made = generate_shapes(model, np.array(weights), n_xi, n_eta, grid_faces=faces)
    rows = model.generate(np.array(weights)) if slots else [None] * len(weights)
    suffixes = ["", "_ostia"] + (["_whole"] if slots else [])
    for name, w, (mesh, contours, problems), values in zip(names, weights, made, rows, strict=True):
        files = " ".join(f"shapes/{name}{s}.vtp" for s in suffixes)
        same = first.get(w.tobytes())
        if same is not None:  # the mean again (0 sd along another mode): its files, linked
            for s in suffixes:
                _link(folder / f"{same[0]}{s}.vtp", folder / f"{name}{s}.vtp")
            problems = same[1]
        else:
            # LZMA: the shapes are written once and read rarely, in 0.73 of zlib's bytes
            save_mesh(mesh, folder / f"{name}.vtp", float32=True, compressor="lzma")
            save_mesh(contours, folder / f"{name}_ostia.vtp", float32=True)
            if slots:
                whole = whole_mesh(values, faces, n_xi, model.n_parent_, slots, k)
                save_mesh(whole, folder / f"{name}_whole.vtp", float32=True, compressor="lzma")
                problems = problems + whole_problems(whole, 2 + len(slots))
            first[w.tobytes()] = (name, problems)
        mode = int(np.flatnonzero(w)[0]) + 1 if np.any(w) else 0
        out.append(
            {
                "name": name,
                "mode": mode,
                "sd": float(w.sum()),
                "mesh": mesh,
                "files": files,
                "contour_lines": int(contours.n_lines),
                "plausible": not problems,
                "problems": "; ".join(problems),
            }
        )
    return out


def _link(existing, path) -> None:
    """``path`` as a second name of the file ``existing`` (a copy where the file system has no
    hard links): a shape generated twice is stored once."""
    import os
    import shutil

    try:
        os.link(existing, path)
    except OSError:
        shutil.copyfile(existing, path)


def generated_dataset(shapes: list[dict], parameters: dict):
    """The stage's dataset: per generated shape its mode, weight (sd), files, contour count and
    plausibility."""
    import json

    import xarray as xr

    ds = xr.Dataset(
        {
            "mode": ("shape", np.array([s["mode"] for s in shapes], dtype=np.int64)),
            "sd": ("shape", np.array([s["sd"] for s in shapes]), {"units": "standard deviations"}),
            "files": ("shape", np.array([s["files"] for s in shapes], dtype=object)),
            "contour_lines": (
                "shape",
                np.array([s["contour_lines"] for s in shapes], dtype=np.int64),
            ),
            "plausible": ("shape", np.array([s["plausible"] for s in shapes], dtype=np.int8)),
            "problems": ("shape", np.array([s["problems"] for s in shapes], dtype=object)),
        },
        coords={"shape": np.array([s["name"] for s in shapes], dtype=object)},
    )
    ds.attrs["title"] = "shapes generated from mode weights (stage 12)"
    ds.attrs["parameters"] = json.dumps(parameters, sort_keys=True)
    return ds
