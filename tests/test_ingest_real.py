"""Ingest on every real mesh of ../shared/data/real: each one is ingested or refused with a
reason a person can act on."""

from __future__ import annotations

import json

import pytest

from ssm_lib.geometry.mesh import boundary_loops, edge_face_counts, faces_array
from ssm_lib.pipeline.steps.ingest import ingest_folder, summary_table

REAL_EXPECT_REFUSED = {  # not surfaces: VMTK centerlines shipped beside the prepared mesh
    "saitta_0001_prepped_centerlines": "no surface cells",
    "saitta_0001_prepped_centerlines_ras": "no surface cells",
}


@pytest.mark.real
@pytest.mark.slow
def test_real_meshes_are_ingested(real_data, tmp_path):
    """All 22 real surfaces (8 + 2 prepared saitta, 12 AVT) get through: inlet and outlet found,
    at least two arch branches, an opened manifold mesh with one loop per end; the AVT whole
    aortas are cropped to under 600 mm of centerline; the two centerline files are refused
    because they hold no surface. The record is written next to the test's tmp folder."""
    done, failed = {}, {}
    for folder in sorted(p for p in real_data.iterdir() if p.is_dir()):
        d, f = ingest_folder(folder, workers=2)
        done.update(d)
        failed.update(f)
    record = {"ingested": {k: done[k].summary() for k in sorted(done)}, "refused": failed}
    (tmp_path / "real_ingest.json").write_text(json.dumps(record, indent=1))
    print(summary_table(done, failed))
    assert set(failed) == set(REAL_EXPECT_REFUSED), failed
    for sid, reason in REAL_EXPECT_REFUSED.items():
        assert reason in failed[sid]
    assert len(done) == 22
    for sid, res in done.items():
        roles = [e.role for e in res.aorta.ends]
        assert roles.count("inlet") == 1 and roles.count("outlet") == 1, sid
        assert len(res.aorta.branches) >= 2, (sid, res.aorta.branches)
        assert len(boundary_loops(res.mesh)) == len(res.aorta.ends), sid
        assert edge_face_counts(faces_array(res.mesh))[1].max() == 2, sid
        if sid.startswith("avt_"):
            assert res.aorta.cropped_at_mm is not None and res.aorta.cropped_at_mm < 600, sid
    prepped = done["saitta_0001_prepped_open_ras"]
    assert [e.opened for e in prepped.aorta.ends] == ["loop"] * 6
    assert prepped.aorta.branches == ["BCA", "LCCA", "LSA"]
    assert sum(e.branch == "BCA" for e in prepped.aorta.ends) == 2  # RSA and RCCA
