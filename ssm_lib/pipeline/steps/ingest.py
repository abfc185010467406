"""Stage 00's per-sample work: a mesh (file or synthetic) to a validated, opened, named aorta."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from ssm_lib.errors import SampleWarning
from ssm_lib.geometry.ends import OpenedAorta, open_ends
from ssm_lib.geometry.mesh import validate_surface
from ssm_lib.io.mesh_files import (
    list_meshes,
    read_mesh,
    read_sidecar,
    sample_id,
    samples_by_id,
)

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
            "cropped_mm": None
            if self.aorta.cropped_at_mm is None
            else round(self.aorta.cropped_at_mm, 1),
            "notes": "; ".join(self.aorta.notes + self.warnings),
        }


def ingest_surface(
    mesh,
    sample: str,
    *,
    source: str = "",
    units: str | None = None,
    keep_largest: bool = False,
    distal_cut="auto",
    spacing: float = 1.0,
    overrides: dict | None = None,
) -> IngestedSample:
    """Validate a surface, open and name its ends, crop it to the thorax (see :mod:`ssm_lib.geometry.ends`)."""
    ov = dict(overrides or {})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        surf = validate_surface(
            mesh,
            sample,
            units=ov.pop("units", units),
            keep_largest=ov.pop("keep_largest", keep_largest),
        )
    notes = [f"[{STAGE}] {w.message}" for w in caught if issubclass(w.category, SampleWarning)]
    aorta = open_ends(surf, sample, spacing=spacing, distal_cut=distal_cut, overrides=ov)
    return IngestedSample(sample, source, aorta, int(surf.n_points), notes)


#: sidecar keys that say how a label map becomes a surface (:mod:`ssm_lib.io.label_maps`)
LABEL_MAP_KEYS = ("label", "max_anisotropy", "iso_mm", "sigma_mm", "smoothing", "target_faces")


def ingest_file(path, **kwargs) -> IngestedSample:
    """Read a mesh file or a label map and its sidecar override (``<sample>.json``/``.yaml``)
    and ingest it."""
    path = Path(path)
    sid = sample_id(path)
    overrides = read_sidecar(path)
    surface = {k: overrides.pop(k) for k in LABEL_MAP_KEYS if k in overrides}
    return ingest_surface(
        read_mesh(path, surface), sid, source=str(path), overrides=overrides, **kwargs
    )


def ingest_options(units: str = "", keep_largest: bool = False, distal_cut="auto") -> dict:
    """Keyword arguments of :func:`ingest_surface` from the stage's and the CLI's text options:
    ``units`` "" (refuse m/cm) or mm/cm/m; ``distal_cut`` "auto", "none" or a length in mm."""
    if distal_cut in (None, "none"):
        cut = None
    elif distal_cut == "auto":
        cut = "auto"
    else:
        try:
            cut = float(distal_cut)
        except ValueError:
            raise ValueError(
                f"distal_cut={distal_cut!r}: use 'auto', 'none' or a length in mm"
            ) from None
    return {"units": units or None, "keep_largest": bool(keep_largest), "distal_cut": cut}


def ingest_paths(
    paths, *, workers: int | None = None, progress: bool = False, **kwargs
) -> tuple[dict[str, IngestedSample], dict[str, str]]:
    """Ingest mesh files (and every mesh of the folders among ``paths``), one bad mesh failing
    alone: ({sample: result}, {sample: error}). ``workers`` as :func:`ssm_lib.pipeline.parallel.map_samples`."""
    from ssm_lib.pipeline.parallel import map_samples

    files = []
    for path in map(Path, paths):
        files += list_meshes(path) if path.is_dir() else [path]
    items, refused = samples_by_id(files)
    done, failed = map_samples(
        partial(ingest_file, **kwargs),
        items,
        workers=workers,
        progress=progress,
        desc="ingest",
        stage=STAGE,
        require_one=False,
    )
    return done, dict(
        sorted({**{k: str(e.in_stage(STAGE)) for k, e in refused.items()}, **failed}.items())
    )


def ingest_folder(folder, **kwargs) -> tuple[dict[str, IngestedSample], dict[str, str]]:
    """Every mesh in a folder (see :func:`ingest_paths`)."""
    return ingest_paths([folder], **kwargs)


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
