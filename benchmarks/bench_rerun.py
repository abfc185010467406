"""Benchmark (not a test): what a comment in a drawing module costs a re-run.

    python benchmarks/bench_rerun.py [--synthetic 24] [--tree LABEL=PATH:MODULE ...]

For each source tree (default: this one, with ``ssm_lib/viz/fig_model.py``), in a copy of its
``ssm_lib`` and ``notebooks`` under a temporary folder (nothing in the tree is touched):

1. ``ssm run --synthetic N`` makes every entry (or, with ``--registry-from``, a copy of a registry
   that tree made is used);
2. a no-op re-run (every entry reused) is timed;
3. a comment is appended to MODULE (a path relative to the tree) and the re-run is timed; the
   stages it re-ran are read from the run's summary table.

Trees are run one after the other in one process, so their times compare. An older checkout
(e.g. ``git worktree add /tmp/old c40b9d0``) is measured with
``--tree before=/tmp/old:ssm_lib/figures.py``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _latest(registry: Path) -> dict[str, str]:
    refs = registry / "refs"
    return {p.parent.name: p.read_text().strip() for p in refs.glob("*/latest")}


def _run(copy: Path, registry: Path, n: int) -> tuple[float, list[str], str]:
    env = dict(os.environ, PYTHONPATH=str(copy), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "ssm_lib.cli", "run", "--synthetic", str(n)]
    cmd += ["--registry", str(registry), "--reports", str(copy / "reports")]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"{copy}: ssm run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return dt, proc.stdout


def measure(label: str, tree: Path, module: str, n: int, work: Path, registry_from: Path | None):
    copy = work / label
    for name in ("ssm_lib", "notebooks"):
        shutil.copytree(tree / name, copy / name, ignore=shutil.ignore_patterns("__pycache__"))
    registry = copy / "registry"
    if registry_from is not None:
        shutil.copytree(registry_from, registry)
        made = None
    else:
        made, _ = _run(copy, registry, n)
    before = _latest(registry)
    noop, out = _run(copy, registry, n)
    if _latest(registry) != before:
        print(f"{label}: warning: the no-op re-run made new entries\n{out}")
    target = copy / module
    target.write_text(target.read_text() + "\n# a comment\n")
    before = _latest(registry)
    rerun, _ = _run(copy, registry, n)
    after = _latest(registry)
    ran = sorted(s for s in after if after[s] != before.get(s))  # a new entry: the stage ran
    full = f"full run {made:.0f} s, " if made is not None else ""
    print(
        f"{label}: {full}no-op re-run {noop:.0f} s; after a comment in {module}: {rerun:.0f} s, "
        f"{len(ran)} stages re-run ({', '.join(ran) or 'none'})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic", type=int, default=24)
    ap.add_argument(
        "--tree",
        action="append",
        default=[],
        metavar="LABEL=PATH:MODULE",
        help="a source tree and the drawing module to comment (default: this tree)",
    )
    ap.add_argument(
        "--registry-from",
        action="append",
        default=[],
        metavar="LABEL=PATH",
        help="a registry that tree made already (copied, not changed)",
    )
    ap.add_argument("--work", type=Path, default=None, help="keep the copies and registries here")
    args = ap.parse_args()
    trees = args.tree or [f"after={ROOT}:ssm_lib/viz/fig_model.py"]
    registries = dict(r.split("=", 1) for r in args.registry_from)
    with tempfile.TemporaryDirectory(prefix="bench-rerun-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for spec in trees:
            label, rest = spec.split("=", 1)
            path, module = rest.rsplit(":", 1)
            reg = Path(registries[label]) if label in registries else None
            measure(label, Path(path), module, args.synthetic, Path(work), reg)


if __name__ == "__main__":
    main()
