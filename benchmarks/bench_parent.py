"""Benchmark (not a test): ingest + parent extraction on every real mesh, one process.

    python benchmarks/bench_parent.py [--real DIR]

Prints per mesh the time of each step, the holes (named by branch) and whether the filled parent
is one manifold component with two open ends.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

from ssm_lib.geometry.mesh import boundary_loops, component_sizes, edge_face_counts, faces_array
from ssm_lib.geometry.parent import extract_parent
from ssm_lib.io.mesh_files import list_meshes
from ssm_lib.pipeline.steps.ingest import ingest_file


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--real",
        type=Path,
        default=Path(__file__).resolve().parents[2] / "shared" / "data" / "real",
    )
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    for folder in sorted(d for d in args.real.iterdir() if d.is_dir()):
        for path in list_meshes(folder):
            t0 = time.perf_counter()
            try:
                res = ingest_file(path)
            except Exception as exc:  # a benchmark reports and goes on
                print(f"{path.stem:32s} ingest refused: {str(exc)[:80]}")
                continue
            t1 = time.perf_counter()
            try:
                par = extract_parent(res.aorta, res.sample)
            except Exception as exc:
                print(f"{path.stem:32s} ingest {t1 - t0:5.1f} s  parent FAILED: {exc}")
                continue
            t2 = time.perf_counter()
            ok = (
                len(boundary_loops(par.filled)) == 2
                and len(component_sizes(par.filled)) == 1
                and edge_face_counts(faces_array(par.filled))[1].max() == 2
            )
            print(
                f"{path.stem:32s} ingest {t1 - t0:5.1f} s  parent {t2 - t1:5.1f} s  holes "
                f"{[lp.branch for lp in par.loops]}  filled ok: {ok}",
                flush=True,
            )


if __name__ == "__main__":
    main()
