"""Integrity of the registry and of a cohort run (issue 11): a reused or read entry is checked
against its meta.json, corrupt entries are moved aside by `verify --repair`, a read-only registry
serves a run with nothing to do, and one bad path in a cohort is one refused sample."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest

from ssm_lib.cli import main
from ssm_lib.pipeline.context import StageContext, find_registry
from ssm_lib.pipeline.registry import CorruptEntryError, Registry, Writer
from ssm_lib.pipeline.runner import PipelineError, plan, resolve_parameters, run
from ssm_lib.pipeline.stages import RUN_SETTINGS, Stage


# --------------------------------------------------------------------------- toy stages
def _toy_notebook(path: Path, body: str, params: str) -> None:
    nb = nbformat.v4.new_notebook()
    settings = "\n".join(
        f"{k}: {type(v).__name__} = {v!r}  # run setting" for k, v in RUN_SETTINGS.items()
    )
    nb.cells = [
        nbformat.v4.new_code_cell(params + "\n" + settings, metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell(
            "import numpy as np, xarray as xr\nfrom ssm_lib.pipeline.context import StageContext\n"
            + body
        ),
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nbformat.write(nb, path)


@pytest.fixture
def toy(tmp_path):
    """Two cheap stages: cohort writes samples s0, s1 (uncompressed names), parent reads them."""
    a, b = tmp_path / "a.ipynb", tmp_path / "b.ipynb"
    _toy_notebook(
        a,
        "ctx = StageContext('cohort', registry_dir, output_dir, input_ids)\n"
        "ds = xr.Dataset({'v': ('sample', np.full(2, float(scale)))}, "
        "coords={'sample': ['sampleA', 'sampleB']})\n"
        "ctx.write({'data': ds}, list(ds['sample'].values), {})",
        "scale: int = 1  # a toy parameter",
    )
    _toy_notebook(
        b,
        "ctx = StageContext('parent', registry_dir, output_dir, input_ids)\n"
        "ds = ctx.load('cohort') + offset\n"
        "ctx.write({'data': ds}, list(ds['sample'].values), {})",
        "offset: float = 0.0  # a toy parameter",
    )
    stages = {
        "cohort": Stage("cohort", str(a), (), {"scale": 1}, "toy"),
        "parent": Stage("parent", str(b), ("cohort",), {"offset": 0.0}, "toy"),
    }
    reg = Registry(tmp_path / "reg")

    def go(over=None, registry=reg, log=lambda *_: None):
        return run(
            resolve_parameters(over or {}, stages),
            registry=registry,
            workers=0,
            reports=None,
            stages=stages,
            log=log,
        )

    return reg, stages, go


def _replace_bytes(path: Path, old: bytes, new: bytes) -> None:
    """Change bytes in place, keeping the size (so only the sha256 can tell)."""
    assert len(old) == len(new)
    data = path.read_bytes()
    assert old in data, f"{old!r} not in {path}"
    path.chmod(0o644)
    path.write_bytes(data.replace(old, new, 1))


# --------------------------------------------------------------------------- defect 2
@pytest.mark.slow
def test_a_flipped_sample_name_in_a_reused_entry_stops_the_run(toy):
    """Before: the cohort entry with a sample name changed in its (uncompressed) data.nc was
    reused as fresh and the change spread into a parent entry whose id was a clean run's. Now
    the run stops on that entry, naming it and the file, and writes no parent entry."""
    reg, stages, go = toy
    (_, cid, _), (_, pid, _) = go()
    shutil.rmtree(reg.entry_path("parent", pid))
    _replace_bytes(reg.entry_path("cohort", cid) / "data.nc", b"sampleA", b"sampleX")
    with pytest.raises(PipelineError) as info:
        go()
    assert str(info.value) == (
        f"[cohort] entry {cid} is corrupt (data.nc: sha256 differs from "
        "meta.json): delete it or run ssm registry verify --repair"
    )
    assert not reg.exists("parent", pid)


@pytest.mark.slow
def test_an_input_with_a_changed_byte_is_never_read(toy):
    """A notebook's read of an input entry (StageContext.load -> Entry.open_dataset) checks the
    file's sha256 first: a changed byte raises CorruptEntryError, the data is never returned."""
    reg, stages, go = toy
    (_, cid, _), _ = go()
    ctx = StageContext("parent", str(reg.root), "", f'{{"cohort": "{cid}"}}')
    assert ctx.load("cohort")["sample"].values.tolist() == ["sampleA", "sampleB"]
    _replace_bytes(reg.entry_path("cohort", cid) / "data.nc", b"sampleB", b"sampleY")
    with pytest.raises(CorruptEntryError, match=rf"\[cohort\] entry {cid} is corrupt \(data.nc"):
        ctx.load("cohort")


@pytest.mark.slow
def test_a_tampered_meta_is_corrupt(toy):
    """meta.json whose parameters were edited no longer hashes to its folder's id: corrupt."""
    reg, stages, go = toy
    (_, cid, _), _ = go()
    _replace_bytes(reg.entry_path("cohort", cid) / "meta.json", b'"scale": 1', b'"scale": 7')
    with pytest.raises(PipelineError, match=rf"entry {cid} is corrupt \(meta.json: its id"):
        go()


@pytest.mark.slow
def test_verify_repair_moves_corrupt_entries_aside_and_the_next_run_recomputes(toy, capsys):
    """`ssm registry verify --repair` moves the corrupt entry into .corrupt/ (nothing deleted),
    removes the refs left pointing nowhere, exits 0 when no problem is left; the next run
    recomputes the entry with the id of the clean run and reuses the intact one."""
    reg, stages, go = toy
    (_, cid, _), (_, pid, _) = go()
    _replace_bytes(reg.entry_path("parent", pid) / "data.nc", b"sampleA", b"sampleZ")
    assert main(["registry", "verify", "--registry", str(reg.root)]) == 1
    assert main(["registry", "verify", "--repair", "--registry", str(reg.root)]) == 0
    out = capsys.readouterr().out
    assert "moved aside" in out and "0 problem(s) left" in out
    assert not reg.entry_path("parent", pid).exists()
    assert [p.name.startswith(f"parent-{pid}-") for p in (reg.root / ".corrupt").iterdir()] == [
        True
    ]
    assert reg.get_ref("parent", "latest") is None
    again = go()
    assert again == [("cohort", cid, "fresh"), ("parent", pid, "ran")]
    assert reg.verify() == []


@pytest.mark.slow
def test_the_check_is_cached_only_while_the_file_is_unchanged(toy):
    """Opening an input twice hashes it once (the cache key is size, mtime and inode), and a
    rewrite of the file after the first check is still caught."""
    reg, stages, go = toy
    (_, cid, _), _ = go()
    entry = reg.entry("cohort", cid)
    entry.open_dataset("data")
    entry.open_dataset("data")
    path = entry.path / "data.nc"
    st = path.stat()
    _replace_bytes(path, b"sampleA", b"sampleQ")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1))
    with pytest.raises(CorruptEntryError):
        entry.open_dataset("data")


# --------------------------------------------------------------------------- defect 8 (registry)
@pytest.mark.slow
def test_an_entry_folder_without_meta_stops_the_run_before_any_work(toy):
    """Before: a folder <stage>/<id>/ without meta.json was recomputed, then the run failed on
    it. Now the run stops first, saying what to do, and runs no notebook."""
    reg, stages, go = toy
    planned = plan(resolve_parameters({}, stages), None, stages)
    reg.entry_path("cohort", planned[0].id).mkdir(parents=True)
    logged: list[str] = []
    with pytest.raises(
        PipelineError,
        match=r"has no meta.json\): delete it or run ssm registry "
        r"verify --repair",
    ):
        go(log=logged.append)
    assert not any("running" in line for line in logged)
    moved, _ = reg.repair()
    assert len(moved) == 1 and [s for *_, s in go()] == ["ran", "ran"]


class _LosingRegistry(Registry):
    """A registry where another run commits the identical entry just before this one does."""

    def _commit(self, w: Writer) -> None:
        twin_path = w.path.with_name(w.path.name + "-twin")
        shutil.copytree(w.path, twin_path)
        twin = Writer(self, w.stage, w.id, twin_path, w.parameters, w.inputs, w.code_hash)
        twin.samples, twin.failed = w.samples, w.failed
        super()._commit(twin)
        super()._commit(w)


@pytest.mark.slow
def test_the_loser_of_two_concurrent_runs_says_the_other_entry_was_kept(toy):
    """The run whose identical entry was committed first by another run says so."""
    reg, stages, go = toy
    logged: list[str] = []
    go(registry=_LosingRegistry(reg.root), log=logged.append)
    done = [line for line in logged if ": done in" in line]
    assert len(done) == 2 and all(
        "another run wrote the identical entry first: that one was kept" in line for line in done
    )
    assert reg.verify() == []


def test_a_notebook_run_by_hand_from_notebooks_finds_the_project_registry(tmp_path, monkeypatch):
    """Run by hand (no registry_dir), a notebook in <project>/notebooks/ uses
    <project>/registry, not notebooks/registry, and its scratch output goes under
    <project>/reports/scratch/."""
    monkeypatch.delenv("SSM_REGISTRY", raising=False)
    (tmp_path / "registry").mkdir()
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "notebooks")
    assert find_registry() == tmp_path / "registry"
    ctx = StageContext("cohort")
    assert ctx.registry.root == tmp_path / "registry"
    assert ctx.out == tmp_path / "reports" / "scratch" / "cohort"
    monkeypatch.setenv("SSM_REGISTRY", str(tmp_path / "elsewhere"))
    assert find_registry() == tmp_path / "elsewhere"


# --------------------------------------------------------------------------- defect 5
def _read_only(folder: Path, argv: list[str]) -> list[str]:
    """``argv`` run where ``folder`` is read-only: a read-only bind mount in a private mount
    namespace (root ignores permission bits, so chmod would prove nothing), else, for a user
    without namespaces, the folder's write bits removed."""
    mount = f'mount --bind {folder} {folder} && mount -o remount,bind,ro {folder} && exec "$@"'
    for unshare in (["unshare", "-m"], ["unshare", "-rm"]):
        probe = subprocess.run([*unshare, "sh", "-c", mount, "sh", "true"], capture_output=True)
        if probe.returncode == 0:
            return [*unshare, "sh", "-c", mount, "sh", *argv]
    if os.geteuid() == 0:
        pytest.skip("root without mount namespaces: no way to make a folder read-only here")
    for p in [folder, *folder.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return argv


@pytest.mark.slow
def test_a_read_only_registry_serves_a_run_with_nothing_to_do(tmp_path):
    """Before: a run whose entries were all fresh crashed with a PermissionError traceback on
    refs/<stage>/latest. Now it succeeds and reports what is there; a run that must write says
    in one line that the registry is read-only."""
    reg = tmp_path / "registry"
    common = [
        "--until",
        "cohort",
        "--workers",
        "0",
        "--registry",
        str(reg),
        "--reports",
        str(tmp_path / "reports"),
    ]
    assert main(["run", "--synthetic", "1", *common]) == 0
    # the ref points elsewhere, so an all-fresh run would want to move it
    (reg / "refs" / "cohort" / "latest").write_text("0" * 16 + "\n")
    env = dict(os.environ, PYTHONWARNINGS="ignore")

    def ssm(*args):
        argv = [sys.executable, "-m", "ssm_lib.cli", "run", *args, *common]
        return subprocess.run(
            _read_only(reg, argv), capture_output=True, text=True, env=env, timeout=300
        )

    fresh = ssm("--synthetic", "1")
    assert fresh.returncode == 0, fresh.stderr
    assert "cohort: fresh" in fresh.stdout
    # the run summary reports the entry that is there: 1 sample, none refused
    assert re.search(r"^cohort +fresh +[0-9a-f]{16} +1 +0 ", fresh.stdout, re.MULTILINE), (
        fresh.stdout
    )
    must_write = ssm("--synthetic", "1", "-p", "cohort.seed=4")
    eid = plan(resolve_parameters({"cohort": {"n_synthetic": 1, "seed": 4}}), "cohort")[0].id
    assert must_write.returncode == 2, must_write.stderr
    assert must_write.stderr.strip().splitlines() == [
        f"ssm run: error: [cohort] the registry {reg} is read-only: stage cohort must run "
        f"({eid} is not in it) and cannot be written; use a writable registry (--registry DIR)"
    ]


# --------------------------------------------------------------------------- defects 3, 4, 6
def _good_mesh(folder: Path, name: str = "good.vtp") -> Path:
    from ssm_lib import synthetic

    path = folder / name
    synthetic.make_aorta(synthetic.AortaParams(), "good").to_polydata().save(path)
    return path


def test_the_cohort_fingerprint_survives_unreadable_paths_and_follows_them(tmp_path):
    """Before: the cohort folder's content hash read every file first, so a broken link ended
    the run (exit 2, raw errno) and a folder named x.vtp gave a traceback. Now each is hashed by
    its reason, and repairing the link changes the fingerprint (the stage re-runs)."""
    from ssm_lib.pipeline.steps.cohort import source_fingerprint

    (tmp_path / "good.vtp").write_text("<VTKFile/>")
    (tmp_path / "broken.vtp").symlink_to(tmp_path / "missing.vtp")
    (tmp_path / "dir.vtp").mkdir()
    first = source_fingerprint(str(tmp_path))
    assert first["source_files"] == 3
    (tmp_path / "missing.vtp").write_text("<VTKFile/>")  # the link now resolves
    second = source_fingerprint(str(tmp_path))
    assert second["source_sha256"] != first["source_sha256"]


@pytest.mark.slow
def test_one_bad_path_or_a_shared_stem_is_one_refused_sample(tmp_path):
    """A cohort folder with a good mesh, a broken link, a folder named like a mesh, and a.vtp
    beside a.stl: the cohort stage keeps the good sample and refuses each of the others with its
    reason (both files of sample a named: never silent)."""
    folder = tmp_path / "meshes"
    folder.mkdir()
    good = _good_mesh(folder)
    (folder / "broken.vtp").symlink_to(folder / "nowhere.vtp")
    (folder / "dir.vtp").mkdir()
    shutil.copyfile(good, folder / "a.vtp")
    (folder / "a.stl").write_text("solid a\nendsolid a\n")
    reg = Registry(tmp_path / "registry")
    ((_, eid, _),) = run(
        resolve_parameters({"cohort": {"source": str(folder)}}),
        registry=reg,
        until="cohort",
        workers=0,
        reports=None,
        log=lambda *_: None,
    )
    meta = reg.entry("cohort", eid).meta
    assert meta["samples"] == ["good"]
    assert meta["failed"] == {
        "a": "[cohort] a: two files for sample a: a.stl, a.vtp. keep one",
        "broken": f"[cohort] broken: broken.vtp is a broken symbolic link (to {folder}/"
        "nowhere.vtp). fix or remove it",
        "dir": "[cohort] dir: dir.vtp is a folder, not a mesh file. fix or remove it",
    }


def test_ingest_refuses_both_files_of_one_stem(tmp_path, capsys):
    """`ssm ingest` on a folder with a.vtp and a.stl: both named, neither silently dropped."""
    (tmp_path / "a.vtp").write_text("<VTKFile/>")
    (tmp_path / "a.stl").write_text("solid a\nendsolid a\n")
    assert main(["ingest", str(tmp_path), "--workers", "0"]) == 1
    assert (
        "a  FAILED  [cohort] a: two files for sample a: a.stl, a.vtp. keep one"
        in capsys.readouterr().out
    )


@pytest.mark.slow
def test_every_mesh_refused_ends_with_the_refused_table(tmp_path):
    """Before: `KeyError: "None of ['sample'] are in the columns"`. Now the stage stops with
    "no sample left: nothing to model" and each refused sample with its reason."""
    folder = tmp_path / "meshes"
    folder.mkdir()
    (folder / "empty.vtp").write_bytes(b"")
    (folder / "noise.stl").write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(PipelineError) as info:
        run(
            resolve_parameters({"cohort": {"source": str(folder)}}),
            registry=Registry(tmp_path / "registry"),
            until="cohort",
            workers=0,
            reports=None,
            log=lambda *_: None,
        )
    text = str(info.value)
    assert text.startswith(
        "stage cohort failed: [cohort] no sample left: nothing to model. "
        "All 2 samples were refused:"
    )
    assert "  [cohort] empty: empty.vtp is empty (0 bytes)" in text
    assert "  [cohort] noise: noise.stl is not an STL file" in text
    assert "KeyError" not in text


# --------------------------------------------------------------------------- defects 7, 8
def test_synthetic_zero_is_an_error(tmp_path, capsys):
    """Before: `--synthetic 0` ran the default 24-aorta cohort. Now it is an error."""
    assert main(["run", "--synthetic", "0", "--registry", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.strip() == (
        "ssm run: error: --synthetic 0: N must be at least 1 (at least 3 for a shape model)"
    )
    assert not (tmp_path / "r").exists()
    from ssm_lib.pipeline.steps.cohort import cohort_items

    with pytest.raises(ValueError, match="at least 1 aorta"):
        cohort_items(n_synthetic=0)


def test_a_missing_cohort_folder_is_named_as_the_cohort_folder(tmp_path, capsys):
    """The error names the cohort folder and how to give one, in one line."""
    assert main(["run", "--cohort", str(tmp_path / "nope"), "--registry", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"ssm run: error: cohort folder {tmp_path / 'nope'} does not exist; give an "
        "existing folder of meshes (--cohort DIR or cohort.source)"
    )


@pytest.mark.parametrize(
    "name, content, expected",
    [
        ("empty.vtp", b"", "empty.vtp is empty (0 bytes)"),
        (
            "noise.stl",
            None,
            "noise.stl is not an STL file (neither ASCII, starting with 'solid', "
            "nor binary: 5000 bytes do not match its triangle count)",
        ),
        ("noise.vtp", None, "noise.vtp is not a VTP file (no XML VTKFile header)"),
        ("noise.ply", None, "noise.ply is not a PLY file (no 'ply' header)"),
        (
            "cut.vtp",
            b'<?xml version="1.0"?>\n<VTKFile type="PolyData">',
            "cut.vtp could not be read (Error parsing XML in stream at line 2, column 25",
        ),
    ],
)
def test_unreadable_files_get_messages_a_user_can_act_on(tmp_path, name, content, expected):
    """Before: VTK internals with a memory address, or "FORWARD_DIRECTION: 0". Now the file's
    problem in words, with no address or VTK class in it."""
    from ssm_lib.errors import SampleError
    from ssm_lib.io.mesh_files import read_mesh

    path = tmp_path / name
    path.write_bytes(np.random.default_rng(1).bytes(5000) if content is None else content)
    with pytest.raises(SampleError) as info:
        read_mesh(path)
    text = str(info.value)
    assert expected in text
    assert not re.search(r"0x[0-9a-fA-F]{6,}|\bvtk[A-Z]\w+|FORWARD_DIRECTION", text), text


def test_a_sphere_is_refused_before_the_skeleton(monkeypatch):
    """A closed sphere (about 100 s before it was refused for having no branches) is refused
    from its shape alone: the voxel skeleton is never built."""
    import pyvista as pv

    from ssm_lib.errors import SampleError
    from ssm_lib.geometry import ends

    def no_skeleton(*_, **__):
        raise AssertionError("the skeleton was built")

    monkeypatch.setattr(ends, "build_skeleton", no_skeleton)
    with pytest.raises(
        SampleError,
        match=r"not shaped like a vessel: its length along its main "
        r"axis is 1\.2 times",
    ):
        ends.open_ends(pv.Sphere(radius=60.0, theta_resolution=60, phi_resolution=60), "ball")


def test_a_tube_with_two_ends_is_refused_before_its_caps_are_cut(monkeypatch):
    """A closed straight tube (inlet and outlet, no branch) is refused as soon as the skeleton
    shows two ends: no cap is cut first."""
    import pyvista as pv

    from ssm_lib.errors import SampleError
    from ssm_lib.geometry import ends

    def no_cut(*_, **__):
        raise AssertionError("a cap was cut")

    monkeypatch.setattr(ends, "_open_cap", no_cut)
    tube = pv.Cylinder(radius=12.0, height=200.0, resolution=80, capping=True).triangulate()
    tube = tube.subdivide(2).clean()
    with pytest.raises(
        SampleError,
        match=r"no arch branches found \(2 vessel ends in all: an "
        r"inlet and an outlet only\)",
    ):
        ends.open_ends(tube, "tube")
