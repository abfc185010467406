"""Bytes per aorta of a registry's stages through pca, as its files hold them and as this code
stores the same data: each per-sample part written again through this code's part store (the
parent as a change of its cohort mesh, ``ssm_lib.pipeline.parts.mesh_subset_of``), the parts
stored as changes of their inputs and the cohort entries (remesh, align, pca) re-encoded with
this code's ``netcdf_encoding`` (float64 arrays rounded to ``ROUNDED_BITS``, pca exact).

    python benchmarks/bench_storage.py REGISTRY N

REGISTRY: one ``bench_scale.py`` leaves (``OUT/n96/registry``), made by older code; N its
number of aortas. Prints a Markdown table, MB per aorta before and after."""

from __future__ import annotations

import collections
import os
import sys
import tempfile
from pathlib import Path

import xarray as xr

from ssm_lib.pipeline.parts import EXACT_STAGES, PartStore, as_read, netcdf_encoding

PER_SAMPLE = ["cohort", "parent", "parameterize", "branches", "scale", "vessels", "gsdf"]
#: parts stored as changes of their inputs already: only their own files are re-encoded
CHANGES = {"parameterize", "branches", "scale", "vessels", "gsdf"}


def _encoded_size(path: Path, out: Path, rounded: bool = True) -> int:
    ds = as_read(xr.load_dataset(path, engine="netcdf4"))
    ds.to_netcdf(out, engine="netcdf4", encoding=netcdf_encoding(ds, rounded=rounded))
    return os.path.getsize(out)


def main(registry: Path, n: int) -> None:
    store = PartStore(registry)
    tmp = Path(tempfile.mkdtemp(prefix="ssm-storage-"))
    again = PartStore(tmp)
    before, after = collections.Counter(), collections.Counter()
    cohort_key = {}
    for stage, key in store.keys("cohort"):
        rec = store.record(stage, key)
        if rec:
            cohort_key[rec["sample"]] = key
    for stage in PER_SAMPLE:
        for st, key in store.keys(stage):
            rec = store.record(st, key)
            if not rec:
                continue
            before[stage] += store.size(st, key)
            if stage in CHANGES:
                after[stage] += sum(
                    _encoded_size(store.path(st, key) / f, tmp / "x.nc") for f in rec["files"]
                )
                continue
            datasets = {Path(f).stem: store.read(st, key, Path(f).stem) for f in rec["files"]}
            bases = None
            if stage == "parent" and rec["sample"] in cohort_key:
                ck = cohort_key[rec["sample"]]
                # as the stage's SampleInputs.bases: the input's dataset of the same name
                data = store.read("cohort", ck, "data")
                bases = {"data": ("cohort", ck, store.meta_digest("cohort", ck), data)}
            again.write(stage, key, rec["sample"], datasets, bases)
            after[stage] += again.size(stage, key)
    for stage in ["remesh", "align", "pca"]:
        eid = (registry / "refs" / stage / "latest").read_text().strip()
        for f in sorted((registry / stage / eid).glob("*.nc")):
            before[stage] += f.stat().st_size
            after[stage] += _encoded_size(f, tmp / "x.nc", rounded=stage not in EXACT_STAGES)
    print("| stage | MB/aorta as stored | with this code |\n|---|---|---|")
    for stage in before:
        print(f"| {stage} | {before[stage] / n / 1e6:.3f} | {after[stage] / n / 1e6:.3f} |")
    print(f"| all | {sum(before.values()) / n / 1e6:.3f} | {sum(after.values()) / n / 1e6:.3f} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]))
