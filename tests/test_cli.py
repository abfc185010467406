"""The ssm command line: help for every verb, and the main job's run summary on a small cohort."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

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
    """The `ssm` console script that pip installed (pyproject's [project.scripts]) sits next to
    this Python and runs: `ssm --help` lists the verbs."""
    ssm = Path(sys.executable).parent / "ssm"
    assert ssm.is_file(), f"no console script {ssm}: install the package (pip install -e .)"
    out = subprocess.run([str(ssm), "--help"], capture_output=True, text=True, check=True).stdout
    for verb in VERBS:
        assert verb in out


@pytest.mark.slow
def test_main_job_prints_run_summary(capsys, tmp_path):
    """`ssm run --synthetic 2` runs the cohort notebook into the registry and ends on what it
    made: the cohort's entry with its 2 samples, none refused, and its report; a second run runs
    nothing, says so, and reports the same entry as fresh."""
    reports = tmp_path / "reports"
    args = [
        "run",
        "--synthetic",
        "2",
        "--until",
        "cohort",
        "--workers",
        "0",
        "--registry",
        str(tmp_path / "reg"),
        "--reports",
        str(reports),
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "cohort: running 00_cohort.py" in out
    row = re.search(r"^cohort +ran +([0-9a-f]{16}) +2 +0 +(\S+)$", out, re.MULTILINE)
    assert row and Path(row[2]) == reports / "00_cohort.html" and Path(row[2]).is_file()
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "nothing changed: no stage ran" in out
    assert re.search(rf"^cohort +fresh +{row[1]} +2 +0 ", out, re.MULTILINE)


@pytest.mark.slow
def test_registry_verbs(capsys, tmp_path):
    """list, show, log, tag, verify and export work on a run's entry; verify exits 1 after one
    byte of data.nc is flipped and names the entry."""
    reg = str(tmp_path / "reg")
    assert (
        main(
            [
                "run",
                "--synthetic",
                "1",
                "--until",
                "cohort",
                "--workers",
                "0",
                "--registry",
                reg,
                "--reports",
                str(tmp_path / "reports"),
            ]
        )
        == 0
    )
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
    assert (
        main(["registry", "export", "cohort/paper", str(tmp_path / "x.nc"), "--registry", reg]) == 0
    )
    assert (tmp_path / "x.nc").stat().st_size > 0
    assert main(["registry", "verify", "--registry", reg]) == 0
    # the cohort entry lists its samples' parts: a flipped byte in one part's data names it
    from ssm_lib.pipeline.parts import PartStore
    from ssm_lib.pipeline.registry import Registry

    key = next(iter(Registry(reg).entry("cohort", eid).part_keys().values()))
    data = PartStore(reg).path("cohort", key) / "data.nc"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(["registry", "verify", "--registry", reg]) == 1
    assert eid in capsys.readouterr().out


@pytest.mark.slow
def test_ingest_reports_a_bad_file_and_goes_on(capsys, tmp_path):
    """One unreadable file among good ones fails alone, with its reason in the table."""
    (tmp_path / "junk.stl").write_text("solid nothing\nendsolid nothing\n")
    assert main(["synth", "--n", "1", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert main(["ingest", str(tmp_path), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "synth_000" in out and "junk  FAILED  [cohort] junk:" in out
    assert "2 samples: 1 ingested, 1 refused" in out


def test_synth_leaves_out_an_impossible_draw_and_writes_the_others(capsys, tmp_path, monkeypatch):
    """A draw whose geometry the generator refuses (`ssm synth --n 25` has one: "arch too
    tight") is one line naming the sample and why; the other aortas are written."""
    from ssm_lib import synthetic

    make = synthetic.make_aorta

    def refuse_the_second(params, sid):
        if sid == "synth_001":
            raise ValueError("AortaParams: arch too tight")
        return make(params, sid)

    monkeypatch.setattr(synthetic, "make_aorta", refuse_the_second)
    assert main(["synth", "--n", "2", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "synth_001: refused: AortaParams: arch too tight; left out" in out
    assert "1 of 2 aortas written" in out
    assert sorted(f.name for f in tmp_path.iterdir()) == ["synth_000.truth.json", "synth_000.vtp"]


def test_parser_knows_its_verbs():
    parser = build_parser()
    assert parser.parse_args(["run"]).until is None


@pytest.fixture
def explore_calls(monkeypatch):
    """`ssm explore` with the model loading and the server replaced by recorders."""
    import ssm_lib.cli
    import ssm_lib.viz.explore_app

    calls = []
    monkeypatch.setattr(ssm_lib.cli, "_model_dataset", lambda target, registry: "MODEL")
    monkeypatch.setattr(ssm_lib.viz.explore_app, "serve", lambda *a, **kw: calls.append((a, kw)))
    return calls


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "myhost.example"])
def test_explore_warns_when_listening_beyond_this_machine(capsys, explore_calls, host):
    """--host other than loopback: one line on stderr saying the app has no authentication
    and anyone who can reach the port can drive it; the server is still started."""
    from ssm_lib.viz.explore_app import host_warning

    assert main(["explore", "--host", host, "--port", "0"]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err == host_warning(host) + "\n"
    assert "warning" in err and host in err and "no authentication" in err
    assert "anyone who can reach the port can drive it" in err
    assert explore_calls[0][0] == ("MODEL", host, 0)


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "[::1]"])
def test_explore_is_quiet_on_loopback(capsys, explore_calls, host):
    from ssm_lib.viz.explore_app import host_warning

    assert host_warning(host) is None
    assert main(["explore", "--host", host]) == 0
    assert capsys.readouterr().err == ""


def test_explore_exports_into_one_folder(capsys, explore_calls, tmp_path):
    """--export-dir (default reports/exports) reaches the app; --export (a file path) is gone;
    the address printed once the server listens is the one with the secret."""
    assert main(["explore"]) == 0
    assert main(["explore", "--export-dir", str(tmp_path)]) == 0
    (_, first), (_, second) = explore_calls
    assert first["export_dir"] == Path("reports") / "exports"
    assert second["export_dir"] == tmp_path
    second["on_ready"]("http://127.0.0.1:8080/?secret=abc")
    assert "open http://127.0.0.1:8080/?secret=abc" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["explore", "--export", "x.vtp"])
