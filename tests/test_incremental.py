"""A cohort that grows one scan at a time: adding a mesh to a cohort of mesh files computes
only that mesh in the per-sample stages (00-06), reuses every other sample's stored parts, and
gives the entries a from-scratch run of the grown cohort gives, to the byte of their data."""

from __future__ import annotations

import dataclasses
import shutil

import pytest
import xarray as xr

from ssm_lib.pipeline.registry import Registry
from ssm_lib.pipeline.runner import resolve_parameters, run, status
from ssm_lib.pipeline.stages import STAGES

pytestmark = pytest.mark.slow

PER_SAMPLE = [n for n, s in STAGES.items() if s.per_sample]
UNTIL = "remesh"  # the first cohort stage after the per-sample ones (it pools the landmarks)
GRID_MM = 1.5  # the synthetic meshes' marching grid: coarser than the generator's 1 mm, cheaper


@pytest.fixture(scope="module")
def grown(tmp_path_factory):
    """Four synthetic aortas as VTP files, run through remesh; the fifth added, run again; and
    the five from scratch in a second registry (the same folder, so the same entry ids)."""
    from ssm_lib import synthetic

    root = tmp_path_factory.mktemp("grow")
    folder, spare = root / "cohort", root / "spare"
    folder.mkdir()
    spare.mkdir()
    ids = synthetic.sample_ids(5)
    for i, (p, sid) in enumerate(zip(synthetic.cohort_params(5), ids, strict=True)):
        mesh = synthetic.make_aorta(dataclasses.replace(p, grid_spacing=GRID_MM), sid).to_polydata()
        mesh.save((folder if i < 4 else spare) / f"{sid}.vtp")
    params = resolve_parameters({"cohort": {"source": str(folder)}})
    # in each stage's own process (no cluster): the suite runs two test processes already
    quiet = {"workers": 0, "reports": None, "log": lambda *_: None, "progress": False}
    reg = Registry(root / "registry")
    run(params, registry=reg, until=UNTIL, **quiet)
    shutil.copy(spare / f"{ids[4]}.vtp", folder / f"{ids[4]}.vtp")
    before = status(params, registry=reg)
    second = run(params, registry=reg, until=UNTIL, **quiet)
    scratch = Registry(root / "scratch")
    third = run(params, registry=scratch, until=UNTIL, **quiet)
    return reg, scratch, second, third, before, ids


def test_only_the_new_mesh_is_computed_in_the_per_sample_stages(grown):
    """Counted, not timed: each per-sample stage's entry records the samples it computed."""
    reg, _, second, _, _, ids = grown
    ids_of = {s: i for s, i, _ in second}
    for stage in PER_SAMPLE:
        meta = reg.entry(stage, ids_of[stage]).meta
        assert meta["computed"] == [ids[4]], (stage, meta["computed"])
        assert meta["samples"] == ids and meta["failed"] == {}, stage


def test_status_said_beforehand_what_would_be_computed(grown):
    """`ssm status` after adding the mesh: in every per-sample stage, 1 of 5 to compute."""
    _, _, _, _, before, _ = grown
    said = {stage: why for stage, _, why in before}
    for stage in PER_SAMPLE:
        assert said[stage].startswith("1 of 5 samples to compute, 4 stored"), said[stage]


def test_the_grown_cohort_equals_a_run_from_scratch(grown):
    """Same entry ids, and every dataset of every stage through remesh identical (values,
    coordinates, attributes) to the from-scratch run's."""
    reg, scratch, second, third, _, _ = grown
    assert [(s, i) for s, i, _ in second] == [(s, i) for s, i, _ in third]
    assert all(state == "ran" for _, _, state in third)
    for stage, eid, _ in second:
        a, b = reg.entry(stage, eid), scratch.entry(stage, eid)
        assert a.datasets() == b.datasets()
        for name in a.datasets():
            xr.testing.assert_identical(a.open_dataset(name), b.open_dataset(name))
