"""Benchmark (not a test): the trade-off that sets the whole-aorta model's block weights.

    python benchmarks/bench_vessel_weights.py REGISTRY [--weights 0.25,0.5,1,2,4] [--modes 5]

On the ``align`` entry of REGISTRY (its aligned parents and vessels), a model is fitted for each
``vessel_weight`` (the radius weight set equal), and per block (parent, vessel centerline,
vessel radius; mm) the training reconstruction error and the leave-one-out generalization with
``--modes`` modes are printed, with the share of mode 1..3's variance that lies in the vessel
block. A heavier vessel block describes the vessels with fewer modes at the cost of the parent.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.steps.pca import fit_shape_model, model_shapes
from ssm_lib.shape.evaluation import block_evaluation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("registry", type=Path)
    ap.add_argument("--weights", default="0.25,0.5,1,2,4")
    ap.add_argument("--modes", type=int, default=5)
    args = ap.parse_args()
    reg = Registry(args.registry)
    entry = reg.entry("align", "latest")
    shapes = model_shapes(
        dataset_to_dense(entry.open_dataset("data")), entry.open_dataset("vessels")
    )
    m = args.modes
    print(
        f"{len(shapes.sample_ids)} samples, slots {', '.join(shapes.slots)}, {shapes.k} points "
        f"each; errors with {m} modes (mm): training reconstruction / leave-one-out"
    )
    print(f"{'weight':>6}  {'parent':>13}  {'centerline':>13}  {'radius':>13}  vessel share PC1-3")
    for w in [float(x) for x in args.weights.split(",")]:
        model = fit_shape_model(shapes, vessel_weight=w, radius_weight=w)
        ev = block_evaluation(model, shapes.X, max_modes=m)
        rec, gen = ev["reconstruction"].sel(n_modes=m), ev["generalization"].sel(n_modes=m)
        npar = model.n_parent_
        c = model.components_[:3]
        share = (c[:, npar:] ** 2).sum(axis=(1, 2)) / (c**2).sum(axis=(1, 2))
        cells = [f"{float(rec[b]):5.2f} / {float(gen[b]):5.2f}" for b in range(3)]
        print(f"{w:6.2f}  " + "  ".join(cells) + "  " + ", ".join(f"{x:.2f}" for x in share))


if __name__ == "__main__":
    main()
