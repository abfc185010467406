"""Benchmark (not a test): ingest time per mesh, on one core, for real and synthetic aortas.

    python benchmarks/bench_ingest.py [--real DIR]

Prints, per mesh, the vertex count, the time to validate + find, open and name the ends
(seconds, one process), and the result.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

from ssm_lib import synthetic
from ssm_lib.io.mesh_files import list_meshes
from ssm_lib.pipeline.steps.ingest import ingest_file, ingest_surface


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--real",
        type=Path,
        default=Path(__file__).resolve().parents[2] / "shared" / "data" / "real",
    )
    ap.add_argument("--synthetic", type=int, default=4, help="synthetic aortas (open + closed)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    rows = []
    for ends in ("open", "closed"):
        for p, sid in zip(
            synthetic.cohort_params(args.synthetic, ends=ends), synthetic.sample_ids(args.synthetic)
        ):
            mesh = synthetic.make_aorta(p, sid).mesh
            t = time.perf_counter()
            res = ingest_surface(mesh, sid)
            rows.append(
                (
                    f"{sid} ({ends})",
                    mesh.n_points,
                    time.perf_counter() - t,
                    "+".join(res.aorta.branches),
                )
            )
    for folder in sorted(d for d in args.real.iterdir() if d.is_dir()):
        for path in list_meshes(folder):
            t = time.perf_counter()
            try:
                res = ingest_file(path)
                rows.append(
                    (
                        path.stem,
                        res.input_points,
                        time.perf_counter() - t,
                        "+".join(res.aorta.branches),
                    )
                )
            except Exception as exc:  # report and go on: this is a benchmark
                rows.append((path.stem, 0, time.perf_counter() - t, f"refused: {exc}"[:70]))
    for name, n, sec, what in rows:
        print(f"{name:38s} {n:7d} vertices {sec:6.2f} s  {what}")
    times = [r[2] for r in rows if r[1]]
    print(f"median {sorted(times)[len(times) // 2]:.2f} s, max {max(times):.2f} s per mesh")


if __name__ == "__main__":
    main()
