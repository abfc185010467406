"""Stage 15 and ``ssm sample``: whole aortas drawn from a whole-aorta model, each made into a CFD
case folder (:mod:`ssm_lib.cfd.case`) on the dask workers.

A draw's mode weights are standard normal per mode, truncated at ``sd_limit`` standard deviations
(each weight redrawn until it lies within), from its own generator ``numpy.random.default_rng(
[seed, index])``: draw ``index`` of seed ``seed`` is the same shape whatever else was drawn, and
its case folder is ``case_<index>``. A draw is rejected, counted with its reason and never written
when its parent grid is implausible (:func:`ssm_lib.shape.generate.check_plausible`), its whole
surface is not one manifold piece with one open end per vessel end and no crossing triangles
(:func:`ssm_lib.shape.generate.whole_problems`), or its case fails a check of
:mod:`ssm_lib.cfd.checks`. Draws go on, in batches of the number of cases still missing, until
``n`` are accepted or ``max_draws`` were drawn.
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter
from pathlib import Path

import numpy as np

__all__ = ["draw_weights", "case_job", "sample_cases", "rejection_reason", "cases_dataset"]


def draw_weights(n_modes: int, sd_limit: float, seed: int, index: int) -> np.ndarray:
    """Mode weights (sd) of draw ``index`` of seed ``seed``: a standard normal per mode,
    truncated at +-``sd_limit``."""
    if sd_limit <= 0:
        raise ValueError(f"sd_limit must be positive, got {sd_limit}")
    rng = np.random.default_rng([int(seed), int(index)])
    w = rng.standard_normal(n_modes)
    while (bad := np.abs(w) > sd_limit).any():
        w[bad] = rng.standard_normal(int(bad.sum()))
    return w


def case_job(item: dict) -> dict:
    """One draw on a worker: its whole surface, its plausibility, then its case folder.
    Raises ValueError (the draw is rejected) with the reason."""
    from ssm_lib.cfd.case import make_case
    from ssm_lib.errors import SampleError
    from ssm_lib.shape.generate import check_plausible, shape_mesh, whole_mesh, whole_problems

    values = np.asarray(item["values"], dtype=np.float64)
    faces = np.asarray(item["grid_faces"])
    n_xi, n_eta, n_parent = item["n_xi"], item["n_eta"], item["n_parent"]
    slots = item["slots"]
    t0 = time.perf_counter()
    problems = check_plausible(shape_mesh(values[:n_parent], faces), n_xi, n_eta)
    whole = whole_mesh(values, faces, n_xi, n_parent, slots, item["k"])
    problems += whole_problems(whole, 2 + len(slots))
    if problems:
        raise SampleError(Path(item["folder"]).name, "implausible shape: " + "; ".join(problems))
    whole_s = time.perf_counter() - t0
    root = values[:n_xi, :3].mean(axis=0)  # the grid's first ring (eta = 0): the aortic root
    record = {
        "model": item["model"],
        "seed": item["seed"],
        "draw": item["draw"],
        "sd_limit": item["sd_limit"],
        "weights_sd": [float(v) for v in item["weights"]],
    }
    case = make_case(
        whole,
        slots,
        root,
        Path(item["folder"]),
        edge_size=item["edge_size"],
        extension=item["extension"],
        layers=item["layers"],
        first_layer=item.get("first_layer") or None,
        bc=item["bc"],
        record=record,
        threads=1,
        times={"whole_surface_s": whole_s},
    )
    return case


def rejection_reason(message: str) -> str:
    """The kind of a rejection, for counting: the words before the first detail
    (``implausible shape: whole surface: 2 pieces`` -> ``implausible shape: whole surface``)."""
    text = message.split("]", 1)[-1].split(":", 1)[-1].strip()  # drop "[cases] case_0003:"
    parts = [p.strip() for p in text.split(":")]
    kind = ": ".join(parts[:2]) if len(parts) > 2 else parts[0]
    kind = kind.split(";")[0].split(" (")[0].strip()
    kind = re.sub(r"\d+(\.\d+)?", "N", kind)  # "17 open edges" and "20 open edges" are one kind
    kind = re.sub(r"N(, N)*(, \.\.\.)?", "N", kind)  # "rings 2, 6, 13, ..." and "ring 35" too
    return re.sub(r"\brings? N\b", "rings N", kind)


def sample_cases(
    model,
    model_ds,
    n: int,
    out_dir: str | Path,
    *,
    seed: int = 0,
    modes: int = 0,
    sd_limit: float = 3.0,
    edge_size: float = 1.0,
    extension: float = 0.0,
    layers: int = 3,
    first_layer: float = 0.0,
    bc: dict | None = None,
    max_draws: int | None = None,
    model_id: str = "",
    workers: int | None = 2,
    scheduler: str | None = None,
    progress: bool = True,
    on_round=None,
) -> dict:
    """Draw whole aortas from ``model`` until ``n`` cases are made in ``out_dir``.

    Returns a summary: ``drawn``, ``accepted`` (case name -> its ``case.json``), ``rejected``
    (draw name -> reason), ``reasons`` (kind -> count) and the run's settings. ``on_round``, if
    given, is called with the summary so far after each batch of draws (``ssm sample`` writes
    it, so an interrupted run keeps the record of its finished batches)."""
    from ssm_lib.geometry.remesh import grid
    from ssm_lib.pipeline.parallel import map_samples

    slots = json.loads(model_ds.attrs.get("vessel_slots", "[]"))
    if not slots:
        raise ValueError(
            "this is a parent-only model (pca vessels=none): CFD cases need the head vessels; "
            "build the model with its vessels (the default)"
        )
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    n_modes = int(model.n_components_) if modes <= 0 else min(int(modes), model.n_components_)
    n_xi, n_eta = int(model_ds.attrs["n_xi"]), int(model_ds.attrs["n_eta"])
    faces = model_ds["grid_faces"].values if "grid_faces" in model_ds else grid(n_xi, n_eta).faces
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    max_draws = 10 * n if max_draws is None else int(max_draws)
    common = {
        "grid_faces": faces,
        "n_xi": n_xi,
        "n_eta": n_eta,
        "n_parent": int(model.n_parent_),
        "slots": slots,
        "k": int(model_ds.attrs.get("vessel_k", 0)),
        "model": model_id,
        "seed": int(seed),
        "sd_limit": float(sd_limit),
        "edge_size": float(edge_size),
        "extension": float(extension),
        "layers": int(layers),
        "first_layer": float(first_layer),
        "bc": bc or {},
    }
    settings = {
        "model": model_id,
        "seed": int(seed),
        "modes": n_modes,
        "sd_limit": float(sd_limit),
        "edge_size": float(edge_size),
        "extension": float(extension),
        "layers": int(layers),
        "first_layer": float(first_layer),
        "bc": bc or {},
        "max_draws": max_draws,
    }
    accepted: dict[str, dict] = {}
    rejected: dict[str, str] = {}
    drawn = 0
    t0 = time.perf_counter()
    while len(accepted) < n and drawn < max_draws:
        batch = range(drawn, min(drawn + n - len(accepted), max_draws))
        drawn = batch.stop
        items = {}
        for i in batch:
            w = draw_weights(n_modes, sd_limit, seed, i)
            name = f"case_{i:04d}"
            if (out / name).exists():
                raise FileExistsError(f"{out / name} exists: give an empty --out folder")
            items[name] = common | {
                "draw": i,
                "weights": w,
                "values": model.generate(w[None])[0],
                "folder": str(out / name),
            }
        done, failed = map_samples(
            case_job,
            items,
            workers=min(workers, len(items)) if workers else workers,
            scheduler=scheduler,
            desc=f"cases ({len(accepted)}/{n} made)",
            progress=progress,
            stage="cases",
            require_one=False,
        )
        accepted |= done
        rejected |= failed
        if on_round is not None:
            on_round(_summary(drawn, n, accepted, rejected, t0, settings))
    return _summary(drawn, n, accepted, rejected, t0, settings)


def _summary(drawn, n, accepted, rejected, t0, settings) -> dict:
    return {
        "drawn": drawn,
        "n": n,
        "accepted": dict(sorted(accepted.items())),
        "rejected": dict(sorted(rejected.items())),
        "reasons": dict(Counter(rejection_reason(m) for m in rejected.values()).most_common()),
        "seconds": time.perf_counter() - t0,
        "settings": settings,
    }


def summary_lines(summary: dict) -> list[str]:
    """Human lines of a sampling run: drawn, accepted, the reasons of the rejections, and the
    mesh sizes and times of the cases."""
    acc = summary["accepted"]
    lines = [
        f"{len(acc)} cases made from {summary['drawn']} draws "
        f"({len(summary['rejected'])} rejected) in {summary['seconds']:.0f} s"
    ]
    for kind, count in summary["reasons"].items():
        lines.append(f"  rejected {count}: {kind}")
    if acc:
        tets = [c["mesh"]["tetrahedra"] for c in acc.values()]
        total = [c["times"]["total_s"] + c["times"].get("whole_surface_s", 0) for c in acc.values()]
        dih = min(c["mesh"]["min_dihedral_deg"] for c in acc.values())
        lines.append(
            f"  tetrahedra {min(tets)}-{max(tets)}; min dihedral {dih:.1f} deg; "
            f"{np.mean(total):.1f} s per case (one core)"
        )
    return lines


def cases_dataset(summary: dict, parameters: dict):
    """The stage's dataset: per accepted case its draw, weights, element counts, quality and
    times; the rejected draws and their reasons in attrs."""
    import xarray as xr

    acc = list(summary["accepted"].values())
    names = [c["name"] for c in acc]
    n_modes = summary["settings"]["modes"]
    w = np.array([c["weights_sd"] for c in acc]).reshape(len(acc), n_modes)

    def col(key, sub="mesh"):
        return np.array([c[sub][key] for c in acc], dtype=np.float64)

    ds = xr.Dataset(
        {
            "weights": (("case", "mode"), w, {"units": "standard deviations"}),
            "draw": ("case", np.array([c["draw"] for c in acc], dtype=np.int64)),
            "tetrahedra": ("case", col("tetrahedra").astype(np.int64)),
            "prisms": ("case", col("prisms").astype(np.int64)),
            "boundary_layers": ("case", col("boundary_layers").astype(np.int64)),
            "min_dihedral": ("case", col("min_dihedral_deg"), {"units": "degree"}),
            "max_radius_edge_ratio": ("case", col("max_radius_edge_ratio")),
            "volume": ("case", col("volume_mm3"), {"units": "mm3"}),
            "seconds": ("case", col("total_s", "times"), {"units": "s"}),
        },
        coords={"case": np.array(names, dtype=object), "mode": np.arange(1, n_modes + 1)},
    )
    ds.attrs["title"] = "CFD cases drawn from the model (stage 15)"
    ds.attrs["drawn"] = int(summary["drawn"])
    ds.attrs["rejected"] = json.dumps(summary["rejected"], sort_keys=True)
    ds.attrs["reasons"] = json.dumps(summary["reasons"])
    ds.attrs["parameters"] = json.dumps(parameters, sort_keys=True)
    return ds
