"""The package as users install it: a wheel (not editable) carries every subpackage and the stage
notebooks (package data ``ssm_lib.notebooks``, from the repository's top-level ``notebooks/``),
and the installed ``ssm run`` finds them from any folder."""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import pytest

from ssm_lib.pipeline.stages import STAGES

ROOT = Path(__file__).resolve().parents[1]
#: what a wheel is built from (the rest of a clone is not part of the package)
SOURCES = ("pyproject.toml", "README.md", "constraints.txt", "ssm_lib", "notebooks")
#: the stages the installed package runs: two notebooks, the second reading the first's entry
EARLY = ("cohort", "parent")


def _subpackages() -> list[str]:
    return sorted(
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "ssm_lib").rglob("__init__.py")
        if "__pycache__" not in p.parts
    )


def test_every_subpackage_and_notebook_is_packaged():
    """pyproject lists every ssm_lib subpackage (a new one must be added there) and maps the
    top-level notebooks/ folder to ssm_lib.notebooks, whose package data takes every stage
    notebook (.ipynb, or a jupytext .py)."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert sorted(cfg["packages"]) == sorted(_subpackages() + ["ssm_lib.notebooks"])
    assert cfg["package-dir"] == {"ssm_lib.notebooks": "notebooks"}
    patterns = cfg["package-data"]["ssm_lib.notebooks"]
    for s in STAGES.values():
        assert s.path.parent == ROOT / "notebooks"
        assert any(fnmatch.fnmatch(s.path.name, pat) for pat in patterns), s.path.name


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)


def _clean_env(venv: Path) -> dict[str, str]:
    """The environment of a user of ``venv``: its bin first on PATH (papermill's kernel runs the
    ``python`` found there), and no PYTHONPATH that could bring a source tree's ssm_lib back."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "VIRTUAL_ENV", "SSM_REGISTRY", "PYTHONHOME")
    }
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _copy_sources(dest: Path) -> Path:
    dest.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(
                ROOT / name, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
            )
        else:
            shutil.copyfile(ROOT / name, dest / name)
    return dest


@pytest.mark.slow
def test_the_installed_package_runs_from_any_folder(tmp_path):
    """Build the wheel from a copy of the sources (it holds the notebooks and every
    subpackage), install it (not editable) into a fresh venv and run the installed
    ``ssm run --synthetic 3 --until parent`` from a folder outside the repository: stages cohort
    and parent are done, with the code and the notebooks of the venv (the other stages' notebooks
    are in the wheel, checked above; running them here too took 2 more minutes).

    The venv's dependencies are this test environment's (the locked set ./go installed): a
    ``.pth`` file adds its site-packages after the venv's own (and JUPYTER_PATH its Jupyter data:
    nbconvert's templates), the wheel is installed with ``--no-deps`` and ``pip check`` proves
    its requirements are met. Installing the locked set
    again from the package index (``pip install -c constraints.txt``) took 11 minutes on 2 busy
    cores; set ``SSM_INSTALL_TEST_FULL=1`` to do that instead."""
    t0 = time.perf_counter()
    src = _copy_sources(tmp_path / "src")
    full = os.environ.get("SSM_INSTALL_TEST_FULL", "") not in ("", "0")
    venv = tmp_path / "venv"
    base = getattr(sys, "_base_executable", sys.executable)
    made = _run([base, "-m", "venv", venv])
    py = venv / "bin" / "python"
    if made.returncode != 0 or not py.is_file():
        pytest.skip(f"cannot create a venv with {base}: {made.stderr.strip()[-300:]}")
    env = _clean_env(venv)
    site = Path(
        _run(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], env=env
        ).stdout.strip()
    )

    built = _run(
        [py, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp_path / "dist", src], env=env
    )
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("aorta_ssm-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"ssm_lib/notebooks/{s.path.name}" for s in STAGES.values()} <= names
    assert {f"{p.replace('.', '/')}/__init__.py" for p in _subpackages()} <= names

    if full:
        install = [py, "-m", "pip", "install", "-q", "-c", src / "constraints.txt", wheel]
    else:
        ours = sorted(p for p in map(Path, sys.path) if p.name == "site-packages" and p.is_dir())
        (site / "zz_test_environment.pth").write_text("".join(f"{p}\n" for p in ours))
        env["JUPYTER_PATH"] = str(Path(sys.prefix) / "share" / "jupyter")
        install = [py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel]
    installed = _run(install, env=env)
    assert installed.returncode == 0, installed.stdout[-2000:] + installed.stderr[-2000:]
    checked = _run([py, "-m", "pip", "check"], env=env)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    t_install = time.perf_counter() - t0

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    where = _run(
        [py, "-c", "import ssm_lib.pipeline.stages as s; print(s.__file__); print(s.NOTEBOOKS)"],
        env=env,
        cwd=outside,
    )
    assert where.returncode == 0, where.stderr
    module, notebooks = map(Path, where.stdout.split())
    assert module.is_relative_to(site) and notebooks == site / "ssm_lib" / "notebooks"

    ran = _run(
        [
            venv / "bin" / "ssm",
            "run",
            "--synthetic",
            3,
            "--until",
            EARLY[-1],
            "--workers",
            0,
            "--registry",
            outside / "R",
            "--reports",
            outside / "P",
        ],
        env=env,
        cwd=outside,
        timeout=1800,
    )
    assert ran.returncode == 0, ran.stdout[-3000:] + ran.stderr[-3000:]
    for stage in EARLY:
        assert f"{stage}: done" in ran.stdout, ran.stdout
        assert (outside / "R" / "refs" / stage / "latest").is_file()
    print(
        f"\ninstall ({'full' if full else 'on this environment'}) {t_install:.0f} s, "
        f"ssm run {time.perf_counter() - t0 - t_install:.0f} s"
    )
