"""Benchmark (not a test): the workers' memory allocator, dask's default against the run's.

    python benchmarks/bench_malloc.py [--n 16] [--rounds 2]

The same per-sample work, the synthetic generation of ``--n`` aortas at a 1.5 mm marching grid
(numpy and VTK arrays made and dropped by the hundred), on a 2-worker LocalCluster three ways,
each in a fresh process and alternated ``--rounds`` times:

- ``dask``: dask's default worker environment, ``MALLOC_TRIM_THRESHOLD_=65536``, which also
  stops glibc from raising its mmap threshold (every array over 128 kB is mapped afresh);
- ``run``: the run's own LocalCluster (:func:`ssm_lib.pipeline.parallel._new_local_cluster`),
  which leaves the variable out: glibc's defaults;
- ``tuned``: dask's default environment, then :func:`ssm_lib.pipeline.parallel.tune_worker_malloc`
  in each worker, as a ``dask worker`` started by hand gets it.

Printed per arm: the wall time, the last two tasks' workers' system and user CPU seconds (the
system time is the page faults), and the largest worker's peak RSS.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time


def _task(i: int, tune: bool):
    import resource

    from ssm_lib import synthetic
    from ssm_lib.pipeline.parallel import tune_worker_malloc

    if tune:
        tune_worker_malloc()
    p = synthetic.cohort_params(max(i + 1, 16))[i]
    synthetic.make_aorta(dataclasses.replace(p, grid_spacing=1.5), f"s{i}").to_polydata()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_stime, ru.ru_utime, ru.ru_maxrss / 1024


def _arm(arm: str, n: int) -> None:
    import distributed

    from ssm_lib.pipeline.parallel import _new_local_cluster

    if arm == "run":
        cluster = _new_local_cluster(distributed, 2)
    else:
        cluster = distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=50,
        )
    with cluster, distributed.Client(cluster) as client:
        client.run(lambda: __import__("ssm_lib.synthetic"))
        t = time.perf_counter()
        out = client.gather(client.map(_task, range(n), tune=arm == "tuned"))
        wall = time.perf_counter() - t
    sys_s, user_s = sum(o[0] for o in out[-2:]), sum(o[1] for o in out[-2:])
    print(
        f"{arm:6s} wall {wall:6.1f} s   workers' sys / user {sys_s:5.1f} / {user_s:5.1f} s   "
        f"peak RSS {max(o[2] for o in out):.0f} MB",
        flush=True,
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--arm", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.arm:
        return _arm(args.arm, args.n)
    for _ in range(args.rounds):  # each arm in a process of its own: the nanny edits os.environ
        for arm in ("dask", "run", "tuned"):
            subprocess.run(
                [sys.executable, __file__, "--arm", arm, "--n", str(args.n)],
                check=True,
                stderr=subprocess.DEVNULL,
            )


if __name__ == "__main__":
    main()
