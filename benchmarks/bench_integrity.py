"""Benchmark (not a test): what checking reused entries costs a no-op re-run.

    python benchmarks/bench_integrity.py [REGISTRY]   # default ./registry, after `./go demo`

Before an entry is reused, `ssm run` checks each of its files against the size and sha256 in its
meta.json. Measured side by side in one run on a registry the current code made (so that every
stage is fresh): the no-op `ssm run` through the command line (which includes the check), and
the check alone over the same entries (cold: this process has checked nothing; the files are in
the OS page cache after the first no-op run, as they are on a re-run).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from ssm_lib.pipeline import registry as registry_module
from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import plan, resolve_parameters


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "registry").resolve()
    reg = Registry(root)
    planned = plan(resolve_parameters({}))
    missing = [p.stage.name for p in planned if not reg.exists(p.stage.name, p.id)]
    if missing:
        sys.exit(
            f"{root}: stages {missing} are not fresh for this code; run `ssm run "
            f"--registry {root}` first"
        )
    cmd = [
        sys.executable,
        "-m",
        "ssm_lib.cli",
        "run",
        "--registry",
        str(root),
        "--reports",
        str(root.parent / "reports"),
    ]
    noop, check = [], []
    n_bytes = sum(f["size"] for p in planned for f in reg.entry(p.stage.name, p.id).files.values())
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        noop.append(time.perf_counter() - t)
        registry_module._CHECKED.clear()  # cold: hash every file again
        t = time.perf_counter()
        for p in planned:
            reg.checked_entry(p.stage.name, p.id)
        check.append(time.perf_counter() - t)
    print(f"{len(planned)} fresh entries, {n_bytes / 1e6:.1f} MB in their files")
    print(
        f"no-op ssm run (with the check): {min(noop):.2f} s (best of 3; "
        f"{', '.join(f'{s:.2f}' for s in noop)})"
    )
    print(
        f"the check alone: {min(check):.3f} s (best of 3; "
        f"{', '.join(f'{s:.3f}' for s in check)}): {100 * min(check) / min(noop):.1f} % of the "
        "no-op run"
    )


if __name__ == "__main__":
    main()
