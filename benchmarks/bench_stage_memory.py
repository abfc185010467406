"""The peak RSS of one cohort stage's kernel (and its largest worker) on an existing registry,
for one or more code trees side by side: the stage notebook of each tree is run on the
registry's latest inputs into a scratch folder (nothing is registered), as ``ssm run`` would
run it, and a sampler reads the processes' RSS every 0.2 s.

    python benchmarks/bench_stage_memory.py REGISTRY [--stage remesh] [--code TREE ...]

Use it on the registries ``bench_scale.py`` leaves (``OUT/n96/registry``, ``OUT/n384/registry``)
to see a cohort stage's memory against N without running the per-sample stages again."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = {"remesh": "07_remesh.py", "align": "08_align.py", "pca": "09_pca.py"}


def _child(code: Path, registry: Path, stage: str, out: Path) -> None:
    """Run in a subprocess whose PYTHONPATH is ``code``: the stage notebook, executed."""
    from ssm_lib.pipeline.kernel import execute_notebook
    from ssm_lib.pipeline.notebooks import load_notebook

    execute_notebook(
        load_notebook(code / "notebooks" / STAGES[stage]),
        str(out / "notebook.ipynb"),
        parameters={
            "registry_dir": str(registry),
            "output_dir": str(out),
            "input_ids": "{}",
            "workers": 2,
            "scheduler": "",
            "max_failures": -1,
        },
        cwd=str(out),
        stage=stage,
    )


def measure(code: Path, registry: Path, stage: str) -> dict:
    import psutil

    out = Path(tempfile.mkdtemp(prefix=f"ssm-{stage}-memory-"))
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, __file__, "--child", str(code), str(registry), stage, str(out)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peak = {"kernel": 0, "worker": 0}

    def sample():
        root = psutil.Process(proc.pid)
        while proc.poll() is None:
            try:
                procs = root.children(recursive=True)
            except psutil.Error:
                return
            for p in procs:
                try:
                    line, rss = " ".join(p.cmdline()), p.memory_info().rss
                except psutil.Error:
                    continue
                if "ipykernel" in line:
                    peak["kernel"] = max(peak["kernel"], rss)
                elif "spawn_main" in line or "multiprocessing" in line:
                    peak["worker"] = max(peak["worker"], rss)
            time.sleep(0.2)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    proc.wait()
    t.join()
    if proc.returncode:
        raise SystemExit(f"{stage} with the code of {code} failed ({proc.returncode}); see {out}")
    return {
        "code": str(code),
        "seconds": round(time.perf_counter() - t0, 1),
        "kernel_mb": round(peak["kernel"] / 2**20, 1),
        "worker_mb": round(peak["worker"] / 2**20, 1),
        "output": str(out),
    }


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        code, registry, stage, out = sys.argv[2:6]
        return _child(Path(code), Path(registry), stage, Path(out))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("registry", type=Path)
    ap.add_argument("--stage", default="remesh", choices=sorted(STAGES))
    ap.add_argument("--code", type=Path, nargs="+", default=[ROOT], help="code trees to compare")
    args = ap.parse_args()
    for code in args.code:
        print(json.dumps(measure(code.resolve(), args.registry.resolve(), args.stage)), flush=True)


if __name__ == "__main__":
    main()
