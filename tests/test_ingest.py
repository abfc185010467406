"""Ingest on the synthetic cohort (against its ground truth); the real meshes are in
test_ingest_real.py (a file of their own, so the two run in parallel)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ssm_lib import synthetic as S
from ssm_lib.geometry.mesh import boundary_loops, edge_face_counts, faces_array
from ssm_lib.pipeline.steps.ingest import ingest_surface, summary_table

# every test ingests synthetic aortas (the module's cohort) or real meshes
pytestmark = pytest.mark.slow

CASES = {
    "normal_open": S.AortaParams(),
    "normal_closed": S.AortaParams(ends="closed"),
    "bovine_closed": S.AortaParams(variant="bovine", ends="closed"),
    "four_branch_open": S.AortaParams(variant="four_branch"),
    "aneurysm_closed": S.AortaParams(
        ends="closed", aneurysm_location=0.12, aneurysm_amplitude=8.0, aneurysm_extent=14.0
    ),
}
# Which ingest branch each ground-truth branch must land in, per variant.
EXPECTED = {
    "normal": {"BCA": "BCA", "LCCA": "LCCA", "LSA": "LSA"},
    "bovine": {"BCA": "BCA+LCCA", "LCCA": "BCA+LCCA", "LSA": "LSA"},
    "four_branch": {"BCA": "BCA", "LCCA": "LCCA", "LVA": "ARCH3", "LSA": "LSA"},
}


@pytest.fixture(scope="module")
def ingested():
    out = {}
    for name, p in CASES.items():
        truth = S.make_aorta(p, name)
        out[name] = (truth, ingest_surface(truth.mesh, name))
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_synthetic_ends_named_as_the_ground_truth(ingested, case):
    """Every true vessel end is found once and named right: inlet, outlet, and each head vessel
    in the arch branch the variant implies; the opened mesh is manifold with one loop per end."""
    truth, res = ingested[case]
    ends = res.aorta.ends
    assert len(ends) == len(truth.ends)
    for gt in truth.ends:
        found = min(ends, key=lambda e: np.linalg.norm(e.center - gt.center))
        if gt.name in ("inlet", "outlet"):
            assert found.name == gt.name
        else:
            assert found.role == "branch"
            assert found.branch == EXPECTED[truth.params.variant][gt.name]
            if truth.params.variant == "bovine":  # the trunk's two vessels keep their names
                assert found.name == gt.name
    assert len(boundary_loops(res.mesh)) == len(ends)
    assert edge_face_counts(faces_array(res.mesh))[1].max() == 2


@pytest.mark.parametrize("case", [c for c in CASES if c.endswith("open")])
def test_open_ends_are_the_true_loops(ingested, case):
    """On an open mesh the ends are the loops themselves: centre within 0.5 mm of the true end
    centre (a polygonal loop's centroid vs the circle's centre), radius within 2 %, normal
    within 1 degree, and nothing is cut off (same vertex count)."""
    truth, res = ingested[case]
    assert res.mesh.n_points == truth.mesh.n_points
    for gt in truth.ends:
        e = min(res.aorta.ends, key=lambda e: np.linalg.norm(e.center - gt.center))
        assert np.linalg.norm(e.center - gt.center) < 0.5
        assert e.radius == pytest.approx(gt.radius, rel=0.02)
        assert np.degrees(np.arccos(np.clip(e.normal @ gt.normal, -1, 1))) < 1.0
        assert e.opened == "loop"


@pytest.mark.parametrize("case", [c for c in CASES if c.endswith("closed")])
def test_closed_caps_are_cut_a_few_mm_inside(ingested, case):
    """Flat caps are found from the interior and cut perpendicular to the vessel: each opening
    lies 1-6 mm inside the true end (the cut is placed 1 mm past where the section reaches full
    size, found 1 mm at a time, from a tip voxel of 1 mm), within 12 degrees of the true end
    plane (the axis is a voxel path), with the true radius within 5 %."""
    truth, res = ingested[case]
    for gt in truth.ends:
        e = min(res.aorta.ends, key=lambda e: np.linalg.norm(e.center - gt.center))
        depth = float((gt.center - e.center) @ gt.normal)
        assert 1.0 <= depth <= 6.0, (gt.name, depth)
        assert np.degrees(np.arccos(np.clip(e.normal @ gt.normal, -1, 1))) < 12.0
        assert e.radius == pytest.approx(gt.radius, rel=0.05)
        assert e.opened == "cut"


def test_summary_names_branches_and_counts(ingested):
    done = {name: res for name, (_, res) in ingested.items()}
    table = summary_table(done, {"bad": "[cohort] bad: 3 non-manifold edges"})
    assert "BCA+LCCA+LSA" in table and "BCA+LCCA+ARCH3+LSA" in table
    assert "bad  FAILED  [cohort] bad: 3 non-manifold edges" in table
    assert "6 samples: 5 ingested, 1 refused" in table


def test_sidecar_overrides_what_the_heuristics_decide(tmp_path):
    """A sidecar `<stem>.json` beside the mesh names ends by point: the inlet and outlet given
    the other way round are taken as given, and a branch named at its end gets that name; the
    same override as YAML works the same."""
    from ssm_lib.pipeline.steps.ingest import ingest_file

    truth = S.make_aorta(S.AortaParams(), "sc")
    ends = {e.name: e.center.tolist() for e in truth.ends}
    for suffix, dump in ((".json", json.dumps), (".yaml", None)):
        folder = tmp_path / suffix[1:]
        folder.mkdir()
        truth.mesh.save(folder / "sc.vtp")
        side = {
            "inlet": ends["outlet"],
            "outlet": ends["inlet"],
            "branches": {"TRUNK": ends["BCA"]},
        }
        if dump:
            (folder / "sc.json").write_text(dump(side))
        else:
            import yaml

            (folder / "sc.yaml").write_text(yaml.safe_dump(side))
        res = ingest_file(folder / "sc.vtp")
        by_name = {e.name: e for e in res.aorta.ends}
        assert np.linalg.norm(by_name["inlet"].center - np.array(ends["outlet"])) < 1.0
        assert np.linalg.norm(by_name["outlet"].center - np.array(ends["inlet"])) < 1.0
        assert "TRUNK" in res.aorta.branches
        assert np.linalg.norm(by_name["TRUNK"].center - np.array(ends["BCA"])) < 1.0


def test_a_collection_of_datasets_is_read_one_level_down(tmp_path):
    """A cohort folder with no mesh of its own (``../shared/data/real``: one folder per
    dataset) is read from its immediate subfolders; a dataset's own ``labels/`` one level
    further down is not (its label maps are the same samples); the fingerprint names each
    file by its path under the cohort folder."""
    from ssm_lib.io.mesh_files import list_meshes
    from ssm_lib.pipeline.steps.cohort import source_fingerprint

    for d, names in (("a", ["x.vtp", "y.stl"]), ("b", ["z.ply"]), ("a/labels", ["x.nii.gz"])):
        (tmp_path / d).mkdir(parents=True, exist_ok=True)
        for n in names:
            (tmp_path / d / n).write_bytes(b"not a mesh")
    assert [p.name for p in list_meshes(tmp_path)] == ["x.vtp", "y.stl", "z.ply"]
    assert source_fingerprint(str(tmp_path))["source_files"] == 3
    (tmp_path / "w.vtp").write_bytes(b"")  # a mesh of its own: the folder alone is read
    assert [p.name for p in list_meshes(tmp_path)] == ["w.vtp"]
