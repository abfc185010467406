"""Shared fixtures: small meshes built in code, and where the real meshes are."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REAL_DATA = Path(
    os.environ.get(
        "SSM_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    )
)


def open_cylinder(radius=10.0, length=200.0, n_theta=96, n_z=200):
    """An open triangulated cylinder along z (mm): two boundary loops of known radius."""
    import pyvista as pv

    t = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    z = np.linspace(0, length, n_z)
    T, Z = np.meshgrid(t, z)
    pts = np.c_[radius * np.cos(T).ravel(), radius * np.sin(T).ravel(), Z.ravel()]
    faces = []
    for j in range(n_z - 1):
        for i in range(n_theta):
            a, b = j * n_theta + i, j * n_theta + (i + 1) % n_theta
            c, d = a + n_theta, b + n_theta
            faces += [[3, a, b, d], [3, a, d, c]]
    return pv.PolyData(pts, np.asarray(faces).ravel())


@pytest.fixture
def cylinder():
    return open_cylinder()


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        if os.environ.get("SSM_REQUIRE_REAL_DATA"):
            pytest.fail(f"real meshes not found at {REAL_DATA} (SSM_REQUIRE_REAL_DATA is set)")
        pytest.skip(f"real meshes not found at {REAL_DATA} (set SSM_REAL_DATA)")
    return REAL_DATA


def pytest_collection_modifyitems(config, items):
    """A test that reads the real meshes is `real` and `slow` even if its marks were forgotten, so
    `-m "not slow"` never touches ../shared/data/real and `-m real` finds every such test."""
    for item in items:
        if "real_data" in getattr(item, "fixturenames", ()):
            for name in ("real", "slow"):
                if item.get_closest_marker(name) is None:
                    item.add_marker(name)
