"""Stage 00's per-sample work: a mesh (file or synthetic) to a validated, opened, named aorta."""

from __future__ import annotations

import multiprocessing as mp
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ssm_lib.ends import OpenedAorta, open_ends
from ssm_lib.errors import SampleError
from ssm_lib.mesh import validate_surface
from ssm_lib.mesh_io import list_meshes, read_mesh, read_sidecar, sample_id

STAGE = "cohort"


@dataclass
class IngestedSample:
    """One aorta after ingest: the opened surface (mm) and its named ends."""

    sample: str
    source: str
    aorta: OpenedAorta
    input_points: int
    warnings: list[str] = field(default_factory=list)

    @property
    def mesh(self):
        return self.aorta.mesh

    def summary(self) -> dict:
        ends = self.aorta.ends
        return {
            "sample": self.sample,
            "source": self.source,
            "vertices": int(self.mesh.n_points),
            "ends": len(ends),
            "opened": ",".join(sorted({e.opened for e in ends})),
            "branches": "+".join(self.aorta.branches) or "-",
            "cropped_mm": None if self.aorta.cropped_at_mm is None
            else round(self.aorta.cropped_at_mm, 1),
            "notes": "; ".join(self.aorta.notes + self.warnings),
        }


def ingest_surface(mesh, sample: str, *, source: str = "", units: str | None = None,
                   keep_largest: bool = False, distal_cut="auto", spacing: float = 1.0,
                   overrides: dict | None = None) -> IngestedSample:
    """Validate a surface, open and name its ends, crop it to the thorax (see :mod:`ssm_lib.ends`)."""
    ov = dict(overrides or {})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        surf = validate_surface(mesh, sample, units=ov.pop("units", units),
                                keep_largest=ov.pop("keep_largest", keep_largest))
    notes = [str(w.message) for w in caught if str(w.message).startswith("[")]
    aorta = open_ends(surf, sample, spacing=spacing, distal_cut=distal_cut, overrides=ov)
    return IngestedSample(sample, source, aorta, int(surf.n_points), notes)


def ingest_file(path, **kwargs) -> IngestedSample:
    """Read a mesh file and its sidecar override (``<stem>.json``/``.yaml``) and ingest it."""
    path = Path(path)
    sid = sample_id(path)
    return ingest_surface(read_mesh(path), sid, source=str(path),
                          overrides=read_sidecar(path), **kwargs)


def _ingest_one(job):
    kind, item, kwargs = job
    try:
        if kind == "file":
            return ingest_file(item, **kwargs), None
        from ssm_lib import synthetic

        params, sid = item
        aorta = synthetic.make_aorta(params, sid)
        return ingest_surface(aorta.to_polydata(), sid, source="synthetic", **kwargs), None
    except SampleError as exc:
        return None, (exc.sample, str(exc))
    except Exception as exc:  # a bug or a library failure: still one sample's failure, named
        sid = sample_id(item) if kind == "file" else item[1]
        return None, (sid, f"[{STAGE}] {sid}: unexpected {type(exc).__name__}: {exc}")


def _run(jobs, workers: int | None, progress: bool):
    from tqdm import tqdm

    workers = workers or min(len(jobs), os.cpu_count() or 1)
    done, failed = {}, {}
    if workers <= 1:
        results = map(_ingest_one, jobs)
    else:
        # spawn, not fork: the parent may hold VTK/OpenMP threads, and a forked child can deadlock.
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        results = pool.map(_ingest_one, jobs)
    for res, err in tqdm(results, total=len(jobs), disable=not progress, desc="ingest",
                         unit="sample"):
        if err:
            failed[err[0]] = err[1]
        else:
            done[res.sample] = res
    if workers > 1:
        pool.shutdown()
    return done, failed


def ingest_folder(folder, *, workers: int | None = None, progress: bool = False,
                  **kwargs) -> tuple[dict[str, IngestedSample], dict[str, str]]:
    """Ingest every mesh in a folder: ({sample: result}, {sample: error}) - one bad mesh fails
    alone."""
    jobs = [("file", p, kwargs) for p in list_meshes(folder)]
    return _run(jobs, workers, progress)


def ingest_synthetic(n: int = 24, seed: int = 0, ends: str = "open", *,
                     workers: int | None = None, progress: bool = False, **kwargs):
    """Generate the synthetic cohort (:func:`ssm_lib.synthetic.cohort_params`) and ingest it."""
    from ssm_lib import synthetic

    params = synthetic.cohort_params(n, seed=seed, ends=ends)
    ids = synthetic.sample_ids(n)
    return _run([("synthetic", (p, s), kwargs) for p, s in zip(params, ids)], workers, progress)


def summary_table(done: dict[str, IngestedSample], failed: dict[str, str]) -> str:
    """A plain-text table of a cohort's ingest: one row per sample, failures with their reason."""
    rows = [done[k].summary() for k in sorted(done)]
    cols = ["sample", "vertices", "ends", "opened", "branches", "cropped_mm", "notes"]
    table = [cols] + [[("" if r[c] is None else str(r[c])) for c in cols] for r in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(cols) - 1)]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r[:-1], widths)) + "  " + r[-1] for r in table]
    for k in sorted(failed):
        lines.append(f"{k}  FAILED  {failed[k]}")
    n_ok = len(done)
    verts = [r["vertices"] for r in rows]
    lines.append("")
    lines.append(
        f"{n_ok + len(failed)} samples: {n_ok} ingested, {len(failed)} refused; vertices "
        + (f"{min(verts)}-{max(verts)} (median {int(np.median(verts))})" if verts else "-")
        + f"; ends {sum(r['ends'] for r in rows)}; arch branches "
        + f"{sum(len(done[k].aorta.branches) for k in done)}"
    )
    return "\n".join(lines)
