"""Tests of ssm_lib.pipeline.registry: ids, atomic writes, locking, refs, lineage, verify and export."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import xarray as xr

from ssm_lib.io.canonical import canonical_json
from ssm_lib.pipeline.hashing import code_hash, entry_id
from ssm_lib.pipeline.registry import EntryExistsError, Registry, RegistryError

PY = sys.executable
PARAMS = {"n_xi": 100, "tol": 1e-5, "branches": ("bct", "lcca", "lsa")}
CODE = "c0de" * 16


def _data(n: int = 3) -> xr.Dataset:
    return xr.Dataset(
        {"value": ("sample", np.arange(n, dtype=np.float64))},
        coords={"sample": [f"s{i}" for i in range(n)]},
    )


def _write(reg, stage="cohort", params=PARAMS, inputs=None, code=CODE, ds=None):
    with reg.writer(stage, parameters=params, inputs=inputs or {}, code_hash=code) as w:
        w.write_dataset("data", ds if ds is not None else _data())
    return w.entry


def _child(root, body, *args):
    """Start a python child running ``body`` with ``reg`` = Registry(root)."""
    src = (
        "import sys, time\nfrom ssm_lib.pipeline.registry import Registry\n"
        f"reg = Registry({str(root)!r})\n" + textwrap.dedent(body)
    )
    return subprocess.Popen(
        [PY, "-c", src, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


_CHILD_WRITE = """
    with reg.writer("cohort", parameters={"k": sys.argv[1]}, inputs={}, code_hash="x") as w:
        (w.path / "out.txt").write_text(sys.argv[1])
        print("inside", flush=True)
        time.sleep(float(sys.argv[2]))
    print("done", w.reused, flush=True)
"""


def test_canonical_json_is_stable():
    """Canonical JSON sorts keys, has no whitespace, keeps short float reprs, lists tuples."""
    assert (
        canonical_json({"b": 0.1, "a": (1, np.int64(2)), "c": np.float64(0.5)})
        == '{"a":[1,2],"b":0.1,"c":0.5}'
    )
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


def test_entry_id_depends_on_exactly_its_inputs():
    """Same stage/parameters/inputs/code give the same id (key order irrelevant); changing one
    parameter, one input id or the code hash changes it."""
    base = entry_id("align", PARAMS, {"remesh": "a" * 16}, CODE)
    assert len(base) == 16 and int(base, 16) >= 0
    assert entry_id("align", dict(reversed(PARAMS.items())), {"remesh": "a" * 16}, CODE) == base
    assert entry_id("align", {**PARAMS, "tol": 1e-6}, {"remesh": "a" * 16}, CODE) != base
    assert entry_id("align", PARAMS, {"remesh": "b" * 16}, CODE) != base
    assert entry_id("align", PARAMS, {"remesh": "a" * 16}, "d" + CODE[1:]) != base
    assert entry_id("pca", PARAMS, {"remesh": "a" * 16}, CODE) != base


def _notebook(source: str, outputs: bool, injected: bool) -> dict:
    cells = [
        {
            "cell_type": "code",
            "metadata": {"tags": ["parameters"]},
            "execution_count": None,
            "outputs": [],
            "source": ["n_xi: int = 100  # grid points\n"],
        }
    ]
    if injected:
        cells.append(
            {
                "cell_type": "code",
                "metadata": {"tags": ["injected-parameters"]},
                "execution_count": 2,
                "outputs": [],
                "source": ["n_xi = 7\n"],
            }
        )
    cells.append(
        {
            "cell_type": "code",
            "metadata": {"papermill": {"duration": 1.5}},
            "execution_count": 3 if outputs else None,
            "outputs": [{"output_type": "stream", "name": "stdout", "text": ["7\n"]}]
            if outputs
            else [],
            "source": source,
        }
    )
    return {
        "cells": cells,
        "metadata": {"papermill": {"start_time": "now"}} if outputs else {},
        "nbformat": 4,
        "nbformat_minor": 5,
    }


def test_code_hash_ignores_execution_but_not_edits(tmp_path):
    """Re-executing a notebook (outputs, counts, metadata, injected cell) keeps the code hash;
    editing a source line or a package module the notebook imports changes it (one it does not
    import does not: tests/test_hashing.py)."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text("X = 1\n")
    src = "from pkg.mod import X\nprint(n_xi)\n"
    nb = tmp_path / "nb.ipynb"
    nb.write_text(json.dumps(_notebook(src, outputs=False, injected=False)))
    h0 = code_hash(nb, pkg)
    nb.write_text(json.dumps(_notebook(src, outputs=True, injected=True)))
    assert code_hash(nb, pkg) == h0
    nb.write_text(json.dumps(_notebook(src + "print(1)\n", outputs=False, injected=False)))
    assert code_hash(nb, pkg) != h0
    nb.write_text(json.dumps(_notebook(src, outputs=False, injected=False)))
    (pkg / "mod.py").write_text("X = 2\n")
    assert code_hash(nb, pkg) != h0


def test_meta_is_canonical_and_reproducible(tmp_path):
    """Two writes of the same content give meta.json byte-identical apart from the two time
    fields; meta lists files with sha256/size, samples, versions."""
    texts = []
    for name in ("r1", "r2"):
        e = _write(Registry(tmp_path / name))
        texts.append((e.path / "meta.json").read_text())
        meta = e.meta
        assert meta["files"]["data.nc"]["size"] == (e.path / "data.nc").stat().st_size
        assert meta["samples"] == ["s0", "s1", "s2"]
        assert set(meta["packages"]) >= {
            "numpy",
            "xarray",
            "netCDF4",
            "pyvista",
            "vtk",
            "scipy",
            "scikit-learn",
            "papermill",
            "ssm_lib",
        }
        assert meta["parameters"]["branches"] == ["bct", "lcca", "lsa"]
    strip = [
        [ln for ln in t.splitlines() if '"start_time"' not in ln and '"end_time"' not in ln]
        for t in texts
    ]
    assert strip[0] == strip[1]
    assert len(strip[0]) == len(texts[0].splitlines()) - 2


def test_entry_is_never_overwritten(tmp_path):
    """Writing an existing entry raises EntryExistsError and leaves the entry unchanged."""
    reg = Registry(tmp_path)
    e = _write(reg)
    before = {p.name: p.read_bytes() for p in e.path.iterdir()}
    with pytest.raises(EntryExistsError, match="never overwritten"):
        _write(reg, ds=_data(5))
    assert {p.name: p.read_bytes() for p in e.path.iterdir()} == before
    assert not list((tmp_path / ".tmp").iterdir())


def test_verify_catches_flipped_byte(tmp_path):
    """verify() is empty on a clean registry and reports the entry and file after one byte of
    data.nc is flipped."""
    reg = Registry(tmp_path)
    e = _write(reg)
    other = _write(reg, params={"n_xi": 5})
    assert reg.verify() == []
    p = e.path / "data.nc"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    p.write_bytes(bytes(raw))
    problems = reg.verify()
    assert len(problems) == 1
    assert problems[0].entry == str(e.path) and problems[0].file == "data.nc"
    assert "sha256" in problems[0].message and str(other.path) not in str(problems[0])


def test_exception_in_writer_leaves_nothing(tmp_path):
    """An exception inside the writer propagates and leaves no entry and no temp folder."""
    reg = Registry(tmp_path)
    with (
        pytest.raises(ZeroDivisionError),
        reg.writer("cohort", parameters=PARAMS, inputs={}, code_hash=CODE) as w,
    ):
        w.write_dataset("data", _data())
        1 / 0  # noqa: B018  (the exception under test)
    assert reg.list_entries() == []
    assert not (tmp_path / "cohort").exists() or not list((tmp_path / "cohort").iterdir())
    assert list((tmp_path / ".tmp").iterdir()) == []


def test_sigkilled_writer_leaves_no_entry(tmp_path):
    """A writer SIGKILLed inside the block leaves no entry; readers ignore its temp folder and
    the next writer cleans it and succeeds."""
    reg = Registry(tmp_path)
    child = _child(tmp_path, _CHILD_WRITE, "killed", 60)
    assert child.stdout.readline().strip() == "inside"
    os.kill(child.pid, signal.SIGKILL)
    child.wait(10)
    assert len(list((tmp_path / ".tmp").iterdir())) == 2  # folder + its lock file
    assert reg.list_entries() == [] and reg.verify() == []
    e = _write(reg)
    assert reg.list_entries() == [e.key]
    assert list((tmp_path / ".tmp").iterdir()) == []


def test_concurrent_writers_wait_for_lock(tmp_path):
    """Two processes writing at once while the lock is held both wait, then both commit
    (different entries), or commit once and reuse (same entry); the registry verifies clean."""
    reg = Registry(tmp_path)
    with reg.lock():
        kids = [
            _child(tmp_path, 'print("waiting", flush=True)\n' + textwrap.dedent(_CHILD_WRITE), k, 0)
            for k in ("one", "two", "two")
        ]
        # each child is about to take the lock (a loaded machine may take seconds to start
        # Python; a child that came after the release would find the entry already written)
        assert [k.stdout.readline().strip() for k in kids] == ["waiting"] * 3
        time.sleep(0.5)
        assert all(k.poll() is None for k in kids)  # blocked on the registry lock
        assert reg.list_entries() == []
    outs = [k.communicate(timeout=30) for k in kids]
    assert [k.returncode for k in kids] == [0, 0, 0], outs
    dones = sorted(o[0].splitlines()[-1] for o in outs)
    assert dones == ["done False", "done False", "done True"]
    assert len(reg.list_entries("cohort")) == 2
    assert reg.verify() == []
    assert list((tmp_path / ".tmp").iterdir()) == []


def test_lock_timeout_names_holder(tmp_path):
    """A lock held by another process makes a writer fail after the timeout, naming the pid."""
    holder = _child(
        tmp_path,
        """
        with reg.lock():
            print("locked", flush=True)
            time.sleep(60)
    """,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        reg = Registry(tmp_path, lock_timeout=0.3)
        with pytest.raises(RegistryError, match=f"locked by pid {holder.pid}"):
            _write(reg)
    finally:
        holder.kill()
        holder.wait(10)
    assert reg.list_entries() == []
    _write(reg)  # lock released by the holder's death


def test_refs_and_resolve(tmp_path):
    """resolve() accepts a full id, a ref name and an unambiguous id prefix; errors otherwise."""
    reg = Registry(tmp_path)
    ids = [_write(reg, params={"i": i}).id for i in range(20)]
    eid = ids[0]
    assert reg.resolve("cohort", eid) == eid
    unique = next(eid[:n] for n in range(1, 17) if sum(i.startswith(eid[:n]) for i in ids) == 1)
    assert reg.resolve("cohort", unique) == eid
    reg.set_ref("cohort", "latest", eid)
    assert reg.resolve("cohort", "latest") == eid
    assert reg.entry("cohort", "latest").id == eid
    reg.set_ref("cohort", "latest", ids[1])
    assert reg.get_ref("cohort", "latest") == ids[1]
    assert reg.refs() == {"cohort": {"latest": ids[1]}}
    shared = next((a[:1] for a in ids for b in ids if a != b and a[:1] == b[:1]), None)
    if shared:
        with pytest.raises(RegistryError, match="ambiguous"):
            reg.resolve("cohort", shared)
    with pytest.raises(RegistryError, match="no entry"):
        reg.resolve("cohort", "nonexistent")
    with pytest.raises(RegistryError):
        reg.set_ref("cohort", "bad", "f" * 16)


def test_lineage_and_export(tmp_path):
    """lineage() follows inputs through a 3-entry chain; export() writes one netCDF file that
    opens with xarray and holds the entry's meta and its lineage as JSON attrs."""
    reg = Registry(tmp_path)
    a = _write(reg, "cohort")
    b = _write(reg, "parent", inputs={"cohort": a.id})
    c = _write(reg, "parameterize", inputs={"parent": b.id}, ds=_data(4))
    assert reg.lineage("parameterize", c.id) == [c.key, b.key, a.key]
    with pytest.raises(RegistryError, match="run stage 'parent' first"):
        _write(reg, "gsdf", inputs={"parent": "0" * 16})
    out = reg.export("parameterize", c.id[:8], tmp_path / "share" / "param.nc")
    with xr.open_dataset(out, engine="netcdf4") as ds:
        ds = ds.load()
    np.testing.assert_array_equal(ds["value"].values, np.arange(4.0))
    assert ds.attrs["registry_entry"] == f"parameterize/{c.id}"
    assert json.loads(ds.attrs["registry_meta"])["id"] == c.id
    lineage = json.loads(ds.attrs["registry_lineage"])
    assert [(m["stage"], m["id"]) for m in lineage] == [tuple(k) for k in (c.key, b.key, a.key)]


def test_corrupt_files_give_registry_error_naming_entry(tmp_path):
    """A corrupt meta.json or data.nc gives a RegistryError naming the entry (and verify reports
    it) instead of a raw parser error."""
    reg = Registry(tmp_path)
    e = _write(reg)
    assert reg.entry("cohort", e.id).open_dataset().sizes["sample"] == 3
    (e.path / "data.nc").write_bytes(b"not netcdf")
    with pytest.raises(RegistryError, match=rf"\[cohort\] entry {e.id} is corrupt \(data.nc"):
        reg.entry("cohort", e.id).open_dataset()
    (e.path / "meta.json").write_text('{"id": ')
    with pytest.raises(RegistryError, match=f"cohort/{e.id}.*corrupt"):
        reg.entry("cohort", e.id)
    assert any(p.entry == str(e.path) and p.file == "meta.json" for p in reg.verify())


def test_default_root_from_env(tmp_path, monkeypatch):
    """Registry() uses $SSM_REGISTRY, else ./registry; the constructor creates nothing."""
    monkeypatch.setenv("SSM_REGISTRY", str(tmp_path / "env_reg"))
    assert Registry().root == tmp_path / "env_reg"
    monkeypatch.delenv("SSM_REGISTRY")
    monkeypatch.chdir(tmp_path)
    assert Registry().root == tmp_path / "registry"
    assert not (tmp_path / "registry").exists() and not (tmp_path / "env_reg").exists()


def _parts_entry(reg, stage, keys, params):
    """A per-sample entry listing the parts ``keys`` ({sample: key}), each one sample's data."""
    from ssm_lib.pipeline.parts import PartStore

    store = PartStore(reg.root)
    index = {"datasets": ["data"], "parts": {}}
    for i, (s, k) in enumerate(keys.items()):
        ds = xr.Dataset({"value": ("sample", [float(i)])}, coords={"sample": [s]})
        index["parts"][s] = {"key": k, "sha256": store.write(stage, k, s, {"data": ds})}
    with reg.writer(stage, parameters=params, inputs={}, code_hash=CODE) as w:
        (w.path / "parts.json").write_text(json.dumps(index))
        w.samples = list(keys)
    return w.entry


def test_gc_removes_only_what_no_ref_reaches(tmp_path, capsys):
    """gc lists, then with --yes removes, the entries outside every ref's lineage and the parts
    no kept entry lists; what a ref reaches reads and verifies as before."""
    from ssm_lib.cli import main
    from ssm_lib.pipeline.parts import PartStore

    reg = Registry(tmp_path)
    k1, k2, k3 = ("a" * 24, "b" * 24, "c" * 24)
    kept = _parts_entry(reg, "cohort", {"s0": k1}, {"run": 1})
    old = _parts_entry(reg, "cohort", {"s0": k2}, {"run": 0})
    PartStore(reg.root).write("cohort", k3, "s9", {"data": _data(1)})  # an orphan part
    reg.set_ref("cohort", "latest", kept.id)
    plan = reg.gc()
    assert [(s, i) for s, i, _ in plan.entries] == [("cohort", old.id)]
    assert sorted(k for _, k, _ in plan.parts) == [k2, k3]
    assert reg.exists("cohort", old.id) and PartStore(reg.root).valid("cohort", k2)  # a dry run
    assert main(["registry", "gc", "--registry", str(tmp_path)]) == 0
    assert "would remove 1 entries" in capsys.readouterr().out
    assert main(["registry", "gc", "--yes", "--registry", str(tmp_path)]) == 0
    assert "removed 1 entries" in capsys.readouterr().out
    assert not reg.exists("cohort", old.id)
    assert [k for _, k in PartStore(reg.root).keys("cohort")] == [k1]
    assert reg.verify() == []
    assert float(reg.entry("cohort", "latest").open_dataset()["value"][0]) == 0.0
    assert reg.gc().entries == [] and reg.gc().parts == []


def test_gc_keeps_the_parts_a_kept_part_is_stored_as_a_change_of(tmp_path):
    """A kept entry's part that stores only its change of an input part keeps that input part
    too, although no entry lists it any more; the entry still reads whole."""
    from ssm_lib.pipeline.parts import PartStore

    reg, store = Registry(tmp_path), PartStore(tmp_path)
    kb, kd = "d" * 24, "e" * 24
    base = xr.Dataset({"mesh": ("point", np.arange(2000.0))}, coords={"sample": ["s0"]})
    db = store.write("parent", kb, "s0", {"data": base})
    later = base.assign(gsdf=("point", -np.arange(2000.0)))
    dd = store.write("gsdf", kd, "s0", {"data": later}, {"data": ("parent", kb, db, base)})
    with reg.writer("gsdf", parameters={}, inputs={}, code_hash=CODE) as w:
        index = {"datasets": ["data"], "parts": {"s0": {"key": kd, "sha256": dd}}}
        (w.path / "parts.json").write_text(json.dumps(index))
        w.samples = ["s0"]
    reg.set_ref("gsdf", "latest", w.entry.id)
    plan = reg.gc(apply=True)
    assert plan.parts == [] and {k for _, k, _ in plan.parts_kept} == {kb, kd}
    xr.testing.assert_identical(reg.entry("gsdf", "latest").open_dataset(), later)
    assert reg.verify() == []
    f = store.path("parent", kb) / "data.nc"  # a flipped byte under it: verify names the part
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    problems = reg.verify()
    assert [p.file for p in problems] == ["part of s0"] and "data.nc changed" in problems[0].message
