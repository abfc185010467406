"""Benchmark (not a test): how loose a model is, where, and what the anatomical cuts change.

    python benchmarks/bench_anatomy.py REGISTRY [REGISTRY ...] [--modes 5 10] [--json OUT]

For each REGISTRY (its latest ``align`` and ``pca`` entries), on the parent grid alone (the
thesis's model, every aligned sample, the stage's own ``gsdf_weight``): the variance of the
first 3 modes; leave-one-out generalization and specificity (mean point distance, mm) with
``--modes``; and the leave-one-out error by eta decile (eta < 0.1 is the root, eta > 0.9 the
descending end) and the training reconstruction's. The ``pca`` entry's own curves (the default
model, head vessels included) are printed beside them. Run it on a registry made with
``parent.proximal_mm=0 parent.distal_mm=0`` (each sample's whole extent) and one made with the
defaults (the same anatomy in every sample) to compare the two.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.steps.pca import fit_shape_model, model_shapes
from ssm_lib.shape.evaluation import _loo_reconstructions, specificity
from ssm_lib.shape.model import point_distance

DECILES = np.linspace(0.0, 1.0, 11)


def by_decile(d: np.ndarray, eta: np.ndarray) -> list[float]:
    """Mean of per-vertex errors ``d`` (..., n_vertex) in each eta decile."""
    k = np.clip(np.searchsorted(DECILES, eta, side="right") - 1, 0, 9)
    return [float(d[..., k == j].mean()) for j in range(10)]


def measure(root: Path, modes: list[int]) -> dict:
    reg = Registry(root)
    pca = reg.entry("pca", "latest")
    dense = dataset_to_dense(reg.entry("align", "latest").open_dataset("data"))
    weight = float(pca.parameters.get("gsdf_weight", 1.0))
    shapes = model_shapes(dense, mode="none")
    model = fit_shape_model(shapes, gsdf_weight=weight)
    x = shapes.X
    eta = np.asarray(dense.coords["eta"], float)
    m_max = max(modes)
    loo = np.zeros((len(x), m_max, x.shape[1]))
    for row, m, shape, truth in _loo_reconstructions(x, model, m_max, range(len(x))):
        loo[row, m] = point_distance(shape, truth)
    spec = specificity(model, x, modes, n_samples=200, random_state=0)
    scores = model.transform(x)
    train = {
        m: np.array(
            [point_distance(model.inverse_transform(s[:m]), xi) for s, xi in zip(scores, x)]
        )
        for m in modes
    }
    ev = pca.open_dataset("evaluation")
    own = {
        int(m): (
            float(ev["generalization"].sel(n_modes=m)),
            float(ev["specificity"].sel(n_modes=m)),
        )
        for m in modes
        if m in ev["n_modes"].values
    }
    cl = reg.entry("parent", "latest").open_dataset("centerlines")
    lengths = np.diff(np.r_[0, np.cumsum(cl["cl_count"].values)])  # points per sample
    ab = cl["cl_abscissa"].values
    length = ab[np.cumsum(lengths) - 1]
    return {
        "registry": str(root),
        "samples": len(x),
        "centerline_mm": [float(length.min()), float(np.median(length)), float(length.max())],
        "variance_3": [float(v) for v in model.explained_variance_ratio_[:3]],
        "generalization": {m: float(loo[:, m - 1].mean()) for m in modes},
        "specificity": {int(m): float(v) for m, v in zip(spec.n_modes, spec.mean)},
        "loo_by_decile": {m: by_decile(loo[:, m - 1], eta) for m in modes},
        "train_by_decile": {m: by_decile(train[m], eta) for m in modes},
        "pca_entry": {"samples": len(pca.samples), "generalization_specificity": own},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("registries", type=Path, nargs="+")
    ap.add_argument("--modes", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--json", type=Path, help="write the numbers here too")
    args = ap.parse_args()
    out = [measure(r, args.modes) for r in args.registries]
    for r in out:
        print(f"\n{r['registry']}: {r['samples']} samples on the parent grid")
        lo, med, hi = r["centerline_mm"]
        print(f"  parent centerline {lo:.0f} / {med:.0f} / {hi:.0f} mm (min / median / max)")
        print("  variance of PCs 1-3: " + ", ".join(f"{100 * v:.1f} %" for v in r["variance_3"]))
        for m in args.modes:
            print(
                f"  {m:2d} modes: generalization {r['generalization'][m]:.2f} mm, specificity "
                f"{r['specificity'][m]:.2f} mm"
            )
            print(
                "    LOO by eta decile:   " + " ".join(f"{v:5.2f}" for v in r["loo_by_decile"][m])
            )
            print(
                "    train by eta decile: " + " ".join(f"{v:5.2f}" for v in r["train_by_decile"][m])
            )
        own = r["pca_entry"]
        print(
            f"  the pca entry's own model ({own['samples']} samples): "
            + ", ".join(
                f"{m} modes {g:.2f} / {s:.2f} mm"
                for m, (g, s) in own["generalization_specificity"].items()
            )
            + " (generalization / specificity)"
        )
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
