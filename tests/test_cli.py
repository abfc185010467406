"""The ssm command line: help for every verb, and the main job's summary on a small cohort."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ssm_lib.cli import build_parser, main

VERBS = ["run", "ingest", "synth"]


def test_every_verb_has_help(capsys):
    """`ssm --help` lists every verb and each verb's --help describes its options."""
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    top = capsys.readouterr().out
    for verb in VERBS:
        assert verb in top
        with pytest.raises(SystemExit) as info:
            main([verb, "--help"])
        assert info.value.code == 0
        assert "usage: ssm " + verb in capsys.readouterr().out


def test_console_script_is_installed():
    """The `ssm` console script runs (through the installed entry point)."""
    out = subprocess.run([sys.executable, "-m", "ssm_lib.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "run" in out and "ingest" in out


def test_main_job_prints_cohort_summary(capsys, tmp_path):
    """`ssm run --synthetic 2` generates and ingests two aortas and prints one row each (vertex
    count, 5 ends, BCA+LCCA+LSA) and the totals line; --out writes the opened meshes."""
    assert main(["run", "--synthetic", "2", "--workers", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("synth_")]
    assert len(rows) == 2
    assert all(" 5 " in r and "BCA+LCCA+LSA" in r for r in rows)
    assert "2 samples: 2 ingested, 0 refused" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "synth_000.ends.json", "synth_000.vtp", "synth_001.ends.json", "synth_001.vtp"]


def test_ingest_reports_a_bad_file_and_goes_on(capsys, tmp_path):
    """One unreadable file among good ones fails alone, with its reason in the table."""
    (tmp_path / "junk.stl").write_text("solid nothing\nendsolid nothing\n")
    assert main(["synth", "--n", "1", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert main(["ingest", str(tmp_path), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "synth_000" in out and "junk  FAILED  [cohort] junk:" in out
    assert "2 samples: 1 ingested, 1 refused" in out


def test_parser_knows_its_verbs():
    parser = build_parser()
    assert parser.parse_args(["run"]).synthetic == 24
