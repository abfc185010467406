"""The figures from registry entries: which dataset of which entry each figure reads (the adapter
between the registry and :mod:`ssm_lib.viz.figures`, which knows only datasets)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import xarray as xr

from ssm_lib.viz.figures import write_figures, write_index

#: which datasets of which stage's entry each figure input is (input name -> (stage, dataset))
ENTRY_INPUTS = {
    "cohort": ("cohort", "data"),
    "parent": ("parent", "data"),
    "holes": ("parent", "holes"),
    "centerlines": ("parent", "centerlines"),
    "parameterize": ("parameterize", "data"),
    "branches": ("scale", "data"),
    "scale": ("scale", "data"),
    "gsdf": ("gsdf", "data"),
    "remesh": ("remesh", "data"),
    "align": ("align", "data"),
    "pca": ("pca", "data"),
    "evaluation": ("pca", "evaluation"),
    "reconstruct": ("reconstruct", "data"),
    "whole": ("reconstruct", "whole"),
    "stability": ("pca", "stability"),
    "correlation": ("metrics", "correlation"),
}


def figures_from_entries(entries: Mapping[str, Any], out_dir, **kw) -> tuple[list[dict], Path]:
    """Every figure from registry entries (``{stage: Entry}``; a missing stage skips its
    figures), written to ``out_dir`` with its index page: (records, index path). The figures
    come from the entries' datasets only; nothing is recomputed."""
    inputs, ids = {}, {}
    for name, (stage, dataset) in ENTRY_INPUTS.items():
        entry = entries.get(stage)
        if entry is None or dataset not in entry.datasets():
            continue
        ds = entry.open_dataset(dataset)
        if name in ("branches", "holes"):  # the loops ride with the meshes they index
            loops = entry.open_dataset("loops")
            ds = xr.merge([ds, loops], compat="override", combine_attrs="override")
        if name == "gsdf" and entries.get("scale") is not None:
            # the scaled loops index the same vertices (stage 06 adds fields, not points)
            loops = entries["scale"].open_dataset("loops")
            ds = xr.merge([ds, loops], compat="override", combine_attrs="override")
        inputs[name] = ds
        ids[name] = f"{entry.key.stage}/{entry.key.id}"
    records = write_figures(inputs, out_dir, ids, **kw)
    return records, write_index(records, out_dir)


def figures_from_registry(registry, out_dir, ref: str = "latest") -> tuple[list[dict], Path]:
    """:func:`figures_from_entries` for the ``ref`` entry of every stage that has one."""
    entries = {}
    for stage in {s for s, _ in ENTRY_INPUTS.values()}:
        if registry.get_ref(stage, ref) is not None:
            entries[stage] = registry.entry(stage, ref)
    return figures_from_entries(entries, out_dir)
