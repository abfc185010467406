"""Benchmark (not a test): the pca stage's computations one by one on a registry's latest
``align`` entry, with the traced memory (tracemalloc: numpy's allocations) and the seconds.

    python benchmarks/bench_pca_memory.py REGISTRY

Printed per step (load, dense, shapes, fit, loo, evaluation, blocks, stability, dataset): the
memory held after it, its peak during it, and the seconds since the start; the parameters are
the stage's defaults.
"""

import sys
import time
import tracemalloc

from ssm_lib.io.dataset import dataset_to_dense
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.steps.pca import (
    fit_shape_model,
    model_dataset,
    model_evaluation,
    model_shapes,
)
from ssm_lib.shape.evaluation import block_evaluation, left_out_subset, loo_errors
from ssm_lib.shape.stability import mode_stability

reg = Registry(sys.argv[1])
e = reg.entry("align", "latest")
tracemalloc.start()


def step(name, t0):
    cur, peak = tracemalloc.get_traced_memory()
    print(
        f"{name:12s} now {cur / 1e6:7.1f} MB  peak {peak / 1e6:7.1f} MB  {time.perf_counter() - t0:5.1f} s",
        flush=True,
    )
    tracemalloc.reset_peak()


t = time.perf_counter()
aligned = e.open_dataset("data")
step("load", t)
dense = dataset_to_dense(aligned)
step("dense", t)
shapes = model_shapes(dense, e.open_dataset("vessels"), "all")
step("shapes", t)
print("X", shapes.X.shape, shapes.X.nbytes / 1e6, "MB")
model = fit_shape_model(shapes, 1.0, 0, "auto", 0, 1.0, 1.0)
step("fit", t)
left = left_out_subset(len(shapes.X), 100)
loo = loo_errors(shapes.X, 30, model, left)
step("loo", t)
ev = model_evaluation(
    model,
    shapes.X,
    n_samples=200,
    candidates=16,
    random_state=0,
    max_modes=30,
    left_out=left,
    loo=loo,
)
step("evaluation", t)
bl = block_evaluation(model, shapes.X, max_modes=30, samples=left, loo=loo)
step("blocks", t)
st = mode_stability(model, shapes.X, 10, n_boot=200, random_state=0, left_out=left)
step("stability", t)
ds = model_dataset(model, dense, aligned.attrs, {}, shapes)
step("dataset", t)
