"""Benchmark (not a test): the pipeline at scale, synthetic cohorts of N aortas through
``remesh``, then ``pca``.

    python benchmarks/bench_scale.py [--n 24 96 384] [--out DIR] [--workers 2] [--grid 1.5]
    python benchmarks/bench_scale.py --loo REGISTRY [--keep 12]
    python benchmarks/bench_scale.py --table DIR/bench_scale.json
    python benchmarks/bench_scale.py --again --out DIR
    python benchmarks/bench_scale.py --pca REGISTRY [--grow 1000]
    python benchmarks/bench_scale.py --spec REGISTRY [--candidates 1 2 4 8 16]

The synthetic surfaces are marched on a ``--grid`` of 1.5 mm (the demo's 1 mm costs about twice
as much per aorta; N = 384 at 1 mm would take most of 2 h of 2 cores). For each N, in a fresh
registry under ``--out``, one ``ssm run --synthetic N --until remesh`` and
then one ``--until pca`` (a subprocess each, as a user runs them, one stage at a time:
``--parallel-stages 1``, so that each stage's seconds and CPU are its own), while a sampler polls
the process tree every 0.2 s. Reported per stage:

- seconds, and seconds per aorta (from the run's own "done in" lines);
- the CPU seconds per aorta (user + system, the kernel and every worker): on a shared machine
  the wall-clock seconds also carry its other load, the CPU seconds only the work;
- the peak RSS of the stage's kernel (the notebook's process) and of the largest dask worker;
- bytes per aorta: the stage's entry folder plus, for the per-sample stages, its samples' parts;

then, per stage, the ratio of seconds per aorta and of kernel peak RSS between the two largest
N (the targets: time linear within 25 %, kernel RSS flat within 25 %), and the line through
the points extrapolated to N = 1,000.

``--loo REGISTRY``: the error of the pca stage's large-cohort shortcut (``loo_samples``: leave
out only that many shapes, evenly spaced) against the exact leave-one-out, on the registry's
latest ``align`` entry: the generalization curve and the leave-one-out mode angles with every
shape left out, and with ``--keep`` of them, and the seconds each took.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PER_SAMPLE = ("cohort", "parent", "parameterize", "branches", "scale", "vessels", "gsdf")
STAGES = (*PER_SAMPLE, "remesh", "align", "pca")


def _role(proc) -> str | None:
    """kernel (a stage notebook's ipykernel), worker (a dask worker process) or None."""
    try:
        cmd = " ".join(proc.cmdline())
    except Exception:  # noqa: BLE001 -- gone
        return None
    if "ipykernel" in cmd:
        return "kernel"
    if "multiprocessing" in cmd or "spawn_main" in cmd or "forkserver" in cmd:
        return "worker"
    return None


class Sampler(threading.Thread):
    """Peak RSS (bytes) per stage of the kernel and of the largest worker under ``pid``, and the
    CPU seconds (user + system) the kernel and all workers spent in each stage; the current
    stage is read from the run's output as it streams. The CPU seconds do not count the time a
    process waited for a core, so on a shared, noisy machine they say whether the work per
    aorta grew, where the wall-clock seconds also carry the machine's other load."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        import psutil

        self.root = psutil.Process(pid)
        self.stage = None
        self.peak: dict[str, dict[str, int]] = {}
        self.cpu: dict[str, dict[str, float]] = {}
        self._seen: dict[int, float] = {}  # pid -> CPU seconds at the last poll
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            try:
                procs = self.root.children(recursive=True)
            except Exception:  # noqa: BLE001 -- the run ended
                return
            if self.stage:
                mine = self.peak.setdefault(self.stage, {"kernel": 0, "worker": 0})
                spent = self.cpu.setdefault(self.stage, {"kernel": 0.0, "worker": 0.0})
                for p in procs:
                    role = _role(p)
                    if role is None:
                        continue
                    try:
                        rss = p.memory_info().rss
                        t = p.cpu_times()
                    except Exception:  # noqa: BLE001 -- gone
                        continue
                    mine[role] = max(mine[role], rss)
                    now = t.user + t.system
                    spent[role] += now - self._seen.get(p.pid, 0.0)
                    self._seen[p.pid] = now
            time.sleep(0.2)


def _run(n: int, registry: Path, until: str, workers: int, grid: float) -> tuple[dict, dict]:
    cmd = [
        sys.executable,
        "-m",
        "ssm_lib.cli",
        "run",
        "--synthetic",
        str(n),
        "--until",
        until,
        "--registry",
        str(registry),
        "--reports",
        str(registry.parent / "reports"),
        "--workers",
        str(workers),
        # one stage at a time: the sampler charges what it sees to the stage that started last
        "--parallel-stages",
        "1",
        "-p",
        f"cohort.grid_mm={grid}",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env
    )
    sampler = Sampler(proc.pid)
    sampler.start()
    seconds = {}
    for line in proc.stdout:
        m = re.match(r"(\w+): running ", line)
        if m:
            sampler.stage = m.group(1)
        m = re.match(r"(\w+): done in ([0-9.]+) s \((\d+) samples(?:, (\d+) failed)?", line)
        if m:
            seconds[m.group(1)] = float(m.group(2))
            seconds[f"{m.group(1)}.refused"] = int(m.group(4) or 0)
    proc.wait()
    sampler.stop.set()
    if proc.returncode:
        raise SystemExit(f"ssm run --synthetic {n} --until {until} failed ({proc.returncode})")
    for stage, spent in sampler.cpu.items():
        seconds[f"{stage}.cpu_kernel"] = spent["kernel"]
        seconds[f"{stage}.cpu_workers"] = spent["worker"]
    return seconds, sampler.peak


def _bytes(registry: Path, stage: str) -> int:
    """The stage's latest entry folder, plus the parts it lists."""
    eid = (registry / "refs" / stage / "latest").read_text().strip()
    folder = registry / stage / eid
    total = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    index = folder / "parts.json"
    if index.is_file():
        for rec in json.loads(index.read_text())["parts"].values():
            part = registry / "samples" / stage / rec["key"]
            total += sum(p.stat().st_size for p in part.iterdir())
    return total


def loo_shortcut(registry: Path, keep: int) -> None:
    """Exact leave-one-out against leaving out ``keep`` shapes (see the module docstring)."""
    from ssm_lib.io.dataset import dataset_to_dense
    from ssm_lib.pipeline.registry import Registry
    from ssm_lib.pipeline.steps.pca import fit_shape_model, model_shapes
    from ssm_lib.shape.evaluation import generalization, left_out_subset
    from ssm_lib.shape.stability import mode_stability

    e = Registry(registry).entry("align", "latest")
    shapes = model_shapes(dataset_to_dense(e.open_dataset("data")), e.open_dataset("vessels"))
    model = fit_shape_model(shapes, 1.0, 0, "auto", 0, 1.0, 1.0)
    n = len(shapes.X)
    sub = left_out_subset(n, keep)
    out = {}
    for label, left in (("exact", None), (f"{len(sub)} of {n}", sub)):
        t0 = time.perf_counter()
        gen = generalization(shapes.X, min(10, n - 2), model=model, samples=left)
        st = mode_stability(model, shapes.X, 5, n_boot=0, left_out=left)
        out[label] = (gen.mean, np.median(st.loo, axis=0), time.perf_counter() - t0)
    (g0, a0, t0), (g1, a1, t1) = out.values()
    print(f"{n} shapes; left out: all ({t0:.1f} s) against {len(sub)} ({t1:.1f} s)")
    print("| modes | generalization, exact (mm) | shortcut (mm) | difference (mm) |")
    print("|---|---|---|---|")
    for m in (1, 2, 3, 5, 10):
        if m <= len(g0):
            print(f"| {m} | {g0[m - 1]:.3f} | {g1[m - 1]:.3f} | {g1[m - 1] - g0[m - 1]:+.3f} |")
    print("| mode | LOO angle median, exact (deg) | shortcut (deg) |\n|---|---|---|")
    for k in range(len(a0)):
        print(f"| PC{k + 1} | {a0[k]:.1f} | {a1[k]:.1f} |")


def spec_shortlist(registry: Path, ks: list[int]) -> None:
    """The specificity's shortlist (``candidates`` = k nearest by RMS distance) against the
    exact nearest over every training shape, on the registry's latest ``align`` entry: per
    k, the largest and mean difference of a random shape's distance (mm), the share of random
    shapes whose distance differs, the curve's largest difference, and the seconds."""
    from ssm_lib.io.dataset import dataset_to_dense
    from ssm_lib.pipeline.registry import Registry
    from ssm_lib.pipeline.steps.pca import fit_shape_model, model_shapes
    from ssm_lib.shape.evaluation import specificity

    e = Registry(registry).entry("align", "latest")
    shapes = model_shapes(dataset_to_dense(e.open_dataset("data")), e.open_dataset("vessels"))
    model = fit_shape_model(shapes, 1.0, 0, "auto", 0, 1.0, 1.0)
    n, ms = len(shapes.X), range(1, min(30, len(shapes.X) - 2) + 1)
    t0 = time.perf_counter()
    exact = specificity(model, shapes.X, ms, n_samples=200, random_state=0)
    t_exact = time.perf_counter() - t0
    print(f"{n} shapes, 200 random shapes x {len(ms)} mode counts; exact: {t_exact:.1f} s")
    print(
        "| k | s | random shapes differing | largest difference (mm) | mean (mm) "
        "| curve's largest difference (mm) |\n|---|---|---|---|---|---|"
    )
    for k in ks:
        t0 = time.perf_counter()
        short = specificity(model, shapes.X, ms, n_samples=200, random_state=0, candidates=k)
        dt = time.perf_counter() - t0
        d = short.values - exact.values
        print(
            f"| {k} | {dt:.1f} | {100 * np.mean(d > 1e-9):.2f} % | {d.max():.2e} | "
            f"{d.mean():.1e} | {np.abs(short.mean - exact.mean).max():.2e} |",
            flush=True,
        )


def pca_profile(registry: Path, grow: int = 0) -> None:
    """The pca stage's computations with its defaults on the registry's latest ``align``
    entry, each timed, with the peak of numpy's memory during it (tracemalloc): the fit (on
    the cohort's own matrix, as the stage does), the evaluation curves, the block evaluation,
    the stability (on the float32 cohort and with the leave-one-out's Gram matrix, as the
    stage does).
    ``grow`` > 0: first make the cohort that many shapes by drawing its shapes again with
    replacement, each with 0.5 mm of noise (for timing only: the cost depends on the sizes,
    not on the values)."""
    from ssm_lib.io.dataset import dataset_to_dense
    from ssm_lib.pipeline.registry import Registry
    from ssm_lib.pipeline.steps.pca import (
        as_float32,
        fit_shape_model,
        model_evaluation,
        model_shapes,
    )
    from ssm_lib.shape.evaluation import block_evaluation, left_out_subset, loo_errors
    from ssm_lib.shape.stability import mode_stability

    e = Registry(registry).entry("align", "latest")
    shapes = model_shapes(dataset_to_dense(e.open_dataset("data")), e.open_dataset("vessels"))
    loo = []
    if grow > 0:
        rng = np.random.default_rng(0)
        pick = rng.integers(0, len(shapes.X), grow)
        x = shapes.X[pick] + rng.normal(0.0, 0.5, (grow, *shapes.X.shape[1:]))
        shapes = shapes._replace(X=x, sample_ids=[f"s{i}" for i in range(grow)])
    n = len(shapes.X)
    left = left_out_subset(n, 100)
    steps = {
        "fit": lambda: fit_shape_model(shapes, 1.0, 0, "auto", 0, 1.0, 1.0),
        "leave-one-out": lambda m: loo.append(loo_errors(shapes.X, 30, m, left)),
        "evaluation": lambda m: model_evaluation(
            m,
            shapes.X,
            n_samples=200,
            random_state=0,
            max_modes=30,
            left_out=left,
            candidates=16,
            loo=loo[0],
        ),
        "blocks": lambda m: block_evaluation(m, shapes.X, max_modes=30, samples=left, loo=loo[0]),
        "stability": lambda m: mode_stability(
            m, shapes.X, 10, n_boot=200, left_out=left, gram=loo[0].gram
        ),
    }
    import tracemalloc

    print(f"data matrix: {shapes.X.nbytes / 1e6:.1f} MB")
    tracemalloc.start()
    t0 = time.perf_counter()
    model = steps.pop("fit")()
    shapes = as_float32(shapes)
    print(f"{n} shapes x {shapes.X.shape[1]} rows\n| step | s | peak MB |\n|---|---|---|")
    print(
        f"| fit | {time.perf_counter() - t0:.1f} | {tracemalloc.get_traced_memory()[1] / 1e6:.1f} |"
    )
    for name, step in steps.items():
        tracemalloc.reset_peak()
        t0 = time.perf_counter()
        step(model)
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        print(f"| {name} | {time.perf_counter() - t0:.1f} | {peak:.1f} |", flush=True)
    tracemalloc.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[24, 96, 384])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_scale"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--grid", type=float, default=1.5, help="the synthetic marching grid, mm (the demo's: 1)"
    )
    ap.add_argument("--loo", type=Path, help="measure the leave-one-out shortcut on REGISTRY")
    ap.add_argument("--keep", type=int, default=12)
    ap.add_argument("--spec", type=Path, help="measure the specificity's shortlist on REGISTRY")
    ap.add_argument("--candidates", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument(
        "--pca", type=Path, help="time the pca stage's computations on REGISTRY, with their memory"
    )
    ap.add_argument(
        "--again", action="store_true", help="re-run the pca part on the registries in --out"
    )
    ap.add_argument("--grow", type=int, default=0, help="with --pca: resample to this many")
    ap.add_argument("--table", type=Path, help="print the tables of a saved bench_scale.json")
    args = ap.parse_args()
    if args.loo:
        return loo_shortcut(args.loo, args.keep)
    if args.spec:
        return spec_shortlist(args.spec, args.candidates)
    if args.pca:
        return pca_profile(args.pca, args.grow)
    if args.table:
        rows = {int(n): r for n, r in json.loads(args.table.read_text()).items()}
        return print_table(rows)
    if args.again:
        return again(args.out, args.workers, args.grid)
    saved = args.out / "bench_scale.json"  # the rows of other N measured into this folder
    rows = {int(n): r for n, r in json.loads(saved.read_text()).items()} if saved.is_file() else {}
    for n in args.n:
        registry = args.out / f"n{n}" / "registry"
        if registry.exists():
            raise SystemExit(f"{registry} exists: give a fresh --out")
        t0 = time.perf_counter()
        seconds, peak = _run(n, registry, "remesh", args.workers, args.grid)
        more, peak2 = _run(n, registry, "pca", args.workers, args.grid)
        seconds.update({k: v for k, v in more.items() if k not in seconds})
        peak.update({k: v for k, v in peak2.items() if k not in peak})
        rows[n] = {s: _row(s, n, seconds, peak, registry) for s in STAGES}
        print(f"N = {n}: {time.perf_counter() - t0:.0f} s in all", flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_scale.json").write_text(json.dumps(rows, indent=1))
    print_table(rows)


def _row(stage: str, n: int, seconds: dict, peak: dict, registry: Path) -> dict:
    """One stage's row of the table from a run's seconds and peaks."""
    return {
        "seconds": seconds.get(stage, float("nan")),
        "kernel_mb": peak.get(stage, {}).get("kernel", 0) / 2**20,
        "worker_mb": peak.get(stage, {}).get("worker", 0) / 2**20,
        "mb_per_aorta": _bytes(registry, stage) / n / 1e6,
        "refused": seconds.get(f"{stage}.refused", 0),
        "cpu_kernel": seconds.get(f"{stage}.cpu_kernel", float("nan")),
        "cpu_workers": seconds.get(f"{stage}.cpu_workers", float("nan")),
    }


def again(out: Path, workers: int, grid: float) -> None:
    """Run ``--until pca`` again with this code on the registries of a finished benchmark
    in ``out``, and replace the rows of the stages that ran (the others are cached)."""
    rows = {int(n): r for n, r in json.loads((out / "bench_scale.json").read_text()).items()}
    for n in sorted(rows):
        registry = out / f"n{n}" / "registry"
        seconds, peak = _run(n, registry, "pca", workers, grid)
        for s in STAGES:
            if s in seconds:
                rows[n][s] = _row(s, n, seconds, peak, registry)
        print(f"N = {n}: ran again {sorted(k for k in seconds if '.' not in k)}", flush=True)
    (out / "bench_scale.json").write_text(json.dumps(rows, indent=1))
    print_table(rows)


def _cpu(row: dict) -> float:
    """CPU seconds of a stage's row, kernel and workers (NaN in rows measured before them)."""
    return row.get("cpu_kernel", float("nan")) + row.get("cpu_workers", float("nan"))


def print_table(rows: dict[int, dict]) -> None:
    """The per-stage table, the ratios between the two largest N, the N = 1,000 line."""
    ns = sorted(rows)
    print(
        "\n| stage | N | s | s/aorta | CPU s/aorta | kernel MB | worker MB | MB/aorta | refused |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for s in STAGES:
        for n in ns:
            r = rows[n][s]
            print(
                f"| {s} | {n} | {r['seconds']:.1f} | {r['seconds'] / n:.3f} | "
                f"{_cpu(r) / n:.3f} | {r['kernel_mb']:.0f} | {r['worker_mb']:.0f} | "
                f"{r['mb_per_aorta']:.2f} | {r['refused']} |"
            )
    if len(ns) >= 2:
        a, b = ns[-2], ns[-1]
        print(
            f"\n| stage | s/aorta N={b} / N={a} | s per added aorta N={a}->{b} "
            f"| CPU s/aorta N={b} / N={a} | kernel RSS N={b} / N={a} | s at N=1000 (line) |"
        )
        print("|---|---|---|---|---|---|")
        for s in STAGES:
            t = np.array([rows[n][s]["seconds"] for n in ns])
            slope, icpt = np.polyfit(ns, t, 1)
            ra = (rows[b][s]["seconds"] / b) / (rows[a][s]["seconds"] / a)
            added = (rows[b][s]["seconds"] - rows[a][s]["seconds"]) / (b - a)
            ka = rows[b][s]["kernel_mb"] / max(rows[a][s]["kernel_mb"], 1e-9)
            rc = (_cpu(rows[b][s]) / b) / (_cpu(rows[a][s]) / a)
            print(
                f"| {s} | {ra:.2f} | {added:.3f} | {rc:.2f} | {ka:.2f} | "
                f"{icpt + slope * 1000:.0f} |"
            )
        total = sum(rows[b][s]["mb_per_aorta"] for s in STAGES)
        print(f"\nregistry through pca at N={b}: {total:.2f} MB per aorta")


if __name__ == "__main__":
    main()
