"""CFD cases: the time per case on one core, by step, and a sampling run on 2 workers.

    OMP_NUM_THREADS=1 python benchmarks/bench_cases.py REGISTRY [--edge-size 1.0] [--shapes 3]
    python benchmarks/bench_cases.py REGISTRY --sample 100 [--edge-size 1.0] [--workers 2]

Both take ``--extension R`` (flow extensions, in radii) and ``--layers N`` (boundary-layer
prisms), as ``ssm sample`` does; ``--compare-layers`` makes each shape of the first form twice,
without and with ``--layers`` (3 if not given), side by side in one run.

The first form makes the model's mean and ``--shapes - 1`` draws (seed 0) into cases in one
process, one gmsh thread, and prints per shape the time of the whole surface, of the caps and
their checks, of the volume mesh and of the case's files, with its element count and quality
(target: at most 30 s per case at 1 mm). The second runs ``ssm sample --n N`` on the registry's
model and prints its wall time, the draws against the accepted cases, the rejections' reasons and
the peak resident memory of the whole process tree (the CLI and its dask workers, sampled every
0.2 s) and of its largest process.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def per_case(registry: Path, edge_size: float, shapes: int, extension=0.0, layers=(0,)) -> None:
    from ssm_lib.cfd.case import CaseRefused, make_case
    from ssm_lib.pipeline.registry import Registry
    from ssm_lib.pipeline.steps.cases import draw_weights
    from ssm_lib.shape.generate import whole_mesh
    from ssm_lib.shape.model import ShapeModel

    entry = Registry(registry).entry("pca", "latest")
    ds = entry.open_dataset("data")
    model = ShapeModel.from_dataset(ds)
    slots = json.loads(ds.attrs["vessel_slots"])
    n_xi = int(ds.attrs["n_xi"])
    weights = [np.zeros(model.n_components_)] + [
        draw_weights(model.n_components_, 3.0, 0, i) for i in range(shapes - 1)
    ]
    print(f"model pca/{entry.id}; edge size {edge_size} mm; extension {extension}; one core")
    print(
        "shape    layers  whole s  caps+checks s  volume s  total s  tetrahedra   prisms  "
        "min dihedral  max r/e"
    )
    out = Path(tempfile.mkdtemp(prefix="bench_cases_"))
    try:
        for k, w in enumerate(weights):
            values = model.generate(w[None])[0]
            t0 = time.perf_counter()
            whole = whole_mesh(
                values,
                ds["grid_faces"].values,
                n_xi,
                model.n_parent_,
                slots,
                int(ds.attrs["vessel_k"]),
            )
            t_whole = time.perf_counter() - t0
            name = "mean" if k == 0 else f"draw_{k - 1}"
            for n_layers in layers:
                try:
                    case = make_case(
                        whole,
                        slots,
                        values[:n_xi, :3].mean(axis=0),
                        out / f"{name}_{n_layers}",
                        edge_size=edge_size,
                        extension=extension,
                        layers=n_layers,
                    )
                except CaseRefused as exc:
                    print(f"{name:8s} {n_layers:6d} {t_whole:7.2f}  refused: {exc}")
                    continue
                t = case["times"]
                m = case["mesh"]
                print(
                    f"{name:8s} {n_layers:6d} {t_whole:7.2f}  {t['surface_s']:13.2f}  "
                    f"{t['volume_mesh_s']:8.2f}  {t_whole + t['total_s']:7.2f}  "
                    f"{m['tetrahedra']:10d}  {m['prisms']:7d}  {m['min_dihedral_deg']:12.1f}  "
                    f"{m['max_radius_edge_ratio']:7.1f}"
                )
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _tree_rss(pid: int) -> tuple[int, int]:
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root] + root.children(recursive=True)
    except psutil.NoSuchProcess:
        return 0, 0
    rss = []
    for p in procs:
        try:
            rss.append(p.memory_info().rss)
        except psutil.NoSuchProcess:
            pass
    return sum(rss), max(rss, default=0)


def sample_run(
    registry: Path, n: int, edge_size: float, workers: int, extension=0.0, layers=0, keep=False
) -> None:
    out = Path(tempfile.mkdtemp(prefix="bench_sample_")) / "cases"
    cmd = [
        sys.executable,
        "-m",
        "ssm_lib.cli",
        "sample",
        "--registry",
        str(registry),
        "--n",
        str(n),
        "--edge-size",
        str(edge_size),
        "--workers",
        str(workers),
        "--extension",
        str(extension),
        "--layers",
        str(layers),
        "--out",
        str(out),
    ]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    peak_total = peak_one = 0
    while proc.poll() is None:
        total, one = _tree_rss(proc.pid)
        peak_total, peak_one = max(peak_total, total), max(peak_one, one)
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    print(proc.stdout.read())
    summary = json.loads((out / "sample.json").read_text())
    acc = len(summary["cases"])
    print(
        f"ssm sample --n {n} --edge-size {edge_size} --extension {extension} --layers {layers} "
        f"on {workers} workers: {wall:.0f} s wall, "
        f"{wall / max(acc, 1):.1f} s per accepted case; {acc} accepted of {summary['drawn']} drawn "
        f"({acc / summary['drawn']:.0%}); peak RSS {peak_total / 2**30:.2f} GiB for the process "
        f"tree, {peak_one / 2**30:.2f} GiB for its largest process"
    )
    for kind, count in summary["reasons"].items():
        print(f"  rejected {count}: {kind}")
    cases = [json.loads((out / n / "case.json").read_text()) for n in summary["cases"]]
    if cases:

        def spread(values, fmt="{:.0f}"):
            v = np.asarray(values, dtype=float)
            return (
                f"{fmt.format(v.min())}-{fmt.format(v.max())} (median {fmt.format(np.median(v))})"
            )

        m = [c["mesh"] for c in cases]
        print(f"  s per case on a worker: {spread([c['times']['total_s'] for c in cases])}")
        print(f"  volume mesh s: {spread([c['times']['volume_mesh_s'] for c in cases])}")
        print(f"  tetrahedra: {spread([x['tetrahedra'] for x in m])}")
        print(f"  prisms: {spread([x['prisms'] for x in m])}")
        layered = sum(x["boundary_layers"] > 0 for x in m)
        print(f"  with boundary layers: {layered} of {len(m)}")
        print(f"  min dihedral: {spread([x['min_dihedral_deg'] for x in m], '{:.2f}')}")
        print(
            f"  1st percentile dihedral: {spread([x['min_dihedral_p01_deg'] for x in m], '{:.1f}')}"
        )
        print(f"  max dihedral: {spread([x['max_dihedral_deg'] for x in m], '{:.1f}')}")
        print(f"  radius-edge p99: {spread([x['radius_edge_ratio_p99'] for x in m], '{:.2f}')}")
        print(f"  radius-edge max: {spread([x['max_radius_edge_ratio'] for x in m], '{:.0f}')}")
    if keep:
        print(f"  cases kept in {out}")
    else:
        shutil.rmtree(out.parent, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("registry", type=Path)
    ap.add_argument("--edge-size", type=float, default=1.0)
    ap.add_argument("--shapes", type=int, default=3)
    ap.add_argument("--sample", type=int, default=0, metavar="N")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--extension", type=float, default=0.0)
    ap.add_argument("--layers", type=int, default=0)
    ap.add_argument("--compare-layers", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the sampled cases (--sample)")
    args = ap.parse_args()
    if args.sample:
        sample_run(
            args.registry,
            args.sample,
            args.edge_size,
            args.workers,
            args.extension,
            args.layers,
            args.keep,
        )
    else:
        layers = (0, args.layers or 3) if args.compare_layers else (args.layers,)
        per_case(args.registry, args.edge_size, args.shapes, args.extension, layers)


if __name__ == "__main__":
    main()
