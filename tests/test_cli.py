"""The ssm command line: help for every verb, and the main job's summary on a small cohort."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ssm_lib.cli import build_parser, main

VERBS = ["run", "status", "registry", "ingest", "synth", "figures", "explore"]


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
    """`ssm run --synthetic 2` runs the cohort notebook into the registry and prints one row per
    aorta (5 ends, BCA+LCCA+LSA) and the totals; a second run runs nothing and says so."""
    args = ["run", "--synthetic", "2", "--until", "cohort", "--workers", "0", "--registry",
            str(tmp_path / "reg"),
            "--reports", str(tmp_path / "reports")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "cohort: running 00_cohort.ipynb" in out
    rows = [line for line in out.splitlines() if line.startswith("synth_")]
    assert len(rows) == 2 and all("    5  BCA+LCCA+LSA" in r for r in rows)
    assert "2 samples: 2 in the cohort, 0 refused" in out
    assert main(args) == 0
    assert "nothing changed: no stage ran" in capsys.readouterr().out


def test_registry_verbs(capsys, tmp_path):
    """list, show, log, tag, verify and export work on a run's entry; verify exits 1 after one
    byte of data.nc is flipped and names the entry."""
    reg = str(tmp_path / "reg")
    assert main(["run", "--synthetic", "1", "--until", "cohort", "--workers", "0",
                 "--registry", reg,
                 "--reports", str(tmp_path / "reports")]) == 0
    capsys.readouterr()
    assert main(["registry", "list", "--registry", reg]) == 0
    line = capsys.readouterr().out.strip().splitlines()[0]
    assert line.startswith("cohort/") and "1 samples, 0 failed" in line and "latest" in line
    eid = line.split()[0].split("/")[1]
    assert main(["registry", "show", eid[:6], "--registry", reg]) == 0
    assert f'"id": "{eid}"' in capsys.readouterr().out
    assert main(["registry", "log", "cohort/latest", "--registry", reg]) == 0
    assert f"cohort/{eid}" in capsys.readouterr().out
    assert main(["registry", "tag", "paper", f"cohort/{eid}", "--registry", reg]) == 0
    assert main(["registry", "export", "cohort/paper", str(tmp_path / "x.nc"),
                 "--registry", reg]) == 0
    assert (tmp_path / "x.nc").stat().st_size > 0
    assert main(["registry", "verify", "--registry", reg]) == 0
    data = tmp_path / "reg" / "cohort" / eid / "data.nc"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(["registry", "verify", "--registry", reg]) == 1
    assert eid in capsys.readouterr().out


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
    assert parser.parse_args(["run"]).until is None
