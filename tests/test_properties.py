"""Properties that hold for every input, checked on inputs drawn by hypothesis.

- GPA (stage 08) does not depend on where each shape sits or how it is turned: moving every
  input shape by its own rigid motion moves the result by one common rotation.
- Ostium membership (stage 06) does not depend on where the xi seam is: turning the vessel's
  angle xi by any amount (points and loops together, wrapped into [-pi, pi)) changes nothing,
  and it agrees with an independent point-in-polygon test in the loop's own unwrapped frame.
- The ragged mesh dataset gives back the meshes it was given.
- Canonical JSON: key order does not matter, json.loads gives the value back with floats
  bit-exact, NaN and infinity are refused.

Shapes are built from a seed drawn by hypothesis (random clouds, not hypothesis's own float
arrays) where a degenerate input would make the statement false rather than the code wrong:
GPA's rotations are unique only for point sets that are not collinear.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pyvista as pv
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as PolygonPath

from ssm_lib.geometry.gsdf import membership
from ssm_lib.geometry.mesh import faces_array
from ssm_lib.io.canonical import canonical_json
from ssm_lib.io.dataset import dataset_to_meshes, meshes_to_dataset
from ssm_lib.shape.align import generalized_procrustes, procrustes_distance, proper_rotation

TWO_PI = 2.0 * np.pi
seeds = st.integers(0, 2**32 - 1)


def wrap(a):
    """Angles into [-pi, pi), as membership's docstring says it wraps xi."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % TWO_PI - np.pi


# --------------------------------------------------------------------------- GPA
@st.composite
def rotations(draw):
    """A proper rotation (3, 3) from a unit quaternion (uniform enough; identity included)."""
    q = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 4)))
    n = np.linalg.norm(q)
    assume(n > 0.1)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


translations = st.tuples(*[st.floats(-1000, 1000)] * 3).map(np.array)


@st.composite
def cohorts(draw):
    """(n, v, 3) shapes in mm: one anisotropic random cloud with per-shape noise, each shape
    in its own pose; and for each shape a rigid motion (rotation, translation) to apply."""
    n = draw(st.integers(2, 6))
    v = draw(st.integers(4, 30))
    noise = draw(st.floats(0.01, 0.5))
    rng = np.random.default_rng(draw(seeds))
    base = rng.normal(size=(v, 3)) * [60.0, 30.0, 10.0]
    shapes = base + noise * 30.0 * rng.normal(size=(n, v, 3))
    shapes = np.stack([s @ draw(rotations()) + draw(translations) for s in shapes])
    moves = [(draw(rotations()), draw(translations)) for _ in range(n)]
    return shapes, moves


def _common_rotation(a, b):
    """The rotation R that best maps every shape of a onto the one of b (all centred)."""
    return proper_rotation(a.reshape(-1, 3), b.reshape(-1, 3))


@settings(max_examples=30, deadline=None)
@given(cohorts(), seeds)
def test_gpa_is_invariant_under_rigid_motions_of_its_inputs(cohort, state):
    """generalized_procrustes(X_i @ Q_i + c_i) equals generalized_procrustes(X_i) up to one
    rotation common to all shapes (the result is in the reference shape's frame, and the
    reference moved), with the same reference, mean shape (up to that rotation) and Procrustes
    distances; and each result keeps its own convention aligned = shapes @ R + t."""
    shapes, moves = cohort
    moved = np.stack([s @ q + c for s, (q, c) in zip(shapes, moves, strict=True)])
    kw = {"tol": 1e-10, "max_iter": 200, "random_state": state}
    a = generalized_procrustes(shapes, **kw)
    b = generalized_procrustes(moved, **kw)
    scale = np.abs(shapes - shapes.mean(axis=1, keepdims=True)).max()
    atol = 1e-7 * scale
    assert a.reference == b.reference
    assert a.converged and b.converged
    for res, x in ((a, shapes), (b, moved)):
        np.testing.assert_allclose(
            np.einsum("nvi,nij->nvj", x, res.rotations) + res.translations[:, None, :],
            res.aligned,
            atol=atol,
        )
        np.testing.assert_allclose(res.aligned.mean(axis=1), 0.0, atol=atol)
    r = _common_rotation(a.aligned, b.aligned)
    np.testing.assert_allclose(a.aligned @ r, b.aligned, atol=atol)
    np.testing.assert_allclose(a.mean @ r, b.mean, atol=atol)
    # the common rotation is the one the reference shape was turned by
    np.testing.assert_allclose(r, moves[a.reference][0], atol=1e-6)
    assert procrustes_distance(a.mean, b.mean) < 1e-7
    n = min(len(a.distances), len(b.distances))
    np.testing.assert_allclose(a.distances[:n], b.distances[:n], rtol=1e-6, atol=1e-12)


# --------------------------------------------------------------------------- membership
@st.composite
def ostium_layouts(draw):
    """Points in (xi, eta) and 1 to 3 ostium loops among them.

    Each loop is a star-shaped polygon around its centre (xi_c anywhere, so some cross the
    seam), at most 2.4 rad wide in xi (an ostium does not encircle the vessel), wound either way.
    Returns xi, eta (n,), loops (index arrays), and per loop (centre, local polygon (m, 2)).
    """
    rng = np.random.default_rng(draw(seeds))
    n_free = draw(st.integers(20, 300))
    pts = [np.c_[rng.uniform(-np.pi, np.pi, n_free), rng.uniform(0.0, 1.0, n_free)]]
    loops, frames, start = [], [], n_free
    for _ in range(draw(st.integers(1, 3))):
        c = np.array([draw(st.floats(-np.pi, np.pi, exclude_max=True)), draw(st.floats(0.2, 0.8))])
        half = np.array([draw(st.floats(0.05, 1.2)), draw(st.floats(0.02, 0.15))])
        m = draw(st.integers(3, 24))
        phase = rng.uniform(0, TWO_PI)
        # jitter below 0.25 of the spacing keeps every angular gap below pi, so the polygon is
        # star-shaped around its centre and the centre is inside
        theta = phase + (np.arange(m) + rng.uniform(-0.2, 0.2, m)) * TWO_PI / m
        radius = rng.uniform(0.5, 1.0, m)
        local = np.c_[np.cos(theta), np.sin(theta)] * radius[:, None] * half
        if draw(st.booleans()):
            local = local[::-1]
        # the loop's vertices, then its centre and points near it (inside and outside)
        near = c + rng.uniform(-1.3, 1.3, (40, 2)) * half
        pts += [c + local, c[None], near]
        loops.append(np.arange(start, start + m))
        frames.append((c, local))
        start += m + 1 + len(near)
    xy = np.concatenate(pts)
    return wrap(xy[:, 0]), xy[:, 1], loops, frames


def _near_or_inside(xi, eta, frames, tol=1e-9):
    """Per loop, in its own frame (xi - xi_c wrapped, eta): inside by matplotlib's test, and
    within tol of its boundary (where rounding may decide either way)."""
    inside = np.zeros(len(xi), dtype=bool)
    near = np.zeros(len(xi), dtype=bool)
    for c, local in frames:
        p = np.c_[wrap(xi - c[0]), eta - c[1]]
        inside |= PolygonPath(local).contains_points(p)
        a, b = local, np.roll(local, -1, axis=0)
        ab = b - a
        t = np.clip(np.einsum("pk,ek->pe", p, ab) - np.einsum("ek,ek->e", a, ab), 0, None)
        t = np.minimum(t / np.einsum("ek,ek->e", ab, ab), 1.0)
        closest = a[None] + t[..., None] * ab[None]
        near |= (np.linalg.norm(p[:, None, :] - closest, axis=2) < tol).any(axis=1)
    return inside, near


@settings(max_examples=60, deadline=None)
@given(ostium_layouts(), st.floats(-20.0, 20.0))
def test_membership_does_not_depend_on_where_the_seam_is(layout, alpha):
    """membership(wrap(xi + alpha), eta, loops) == membership(xi, eta, loops) for any alpha,
    and both are -1 exactly inside a loop's polygon drawn in its own frame, 0 on its vertices
    and +1 elsewhere (points within 1e-9 of a polygon's edges are not compared)."""
    xi, eta, loops, frames = layout
    base = membership(xi, eta, loops)
    turned = membership(wrap(xi + alpha), eta, loops)
    inside, near = _near_or_inside(xi, eta, frames)
    on_loop = np.zeros(len(xi), dtype=bool)
    on_loop[np.concatenate(loops)] = True
    expected = np.where(on_loop, 0, np.where(inside, -1, 1))
    keep = ~near | on_loop
    np.testing.assert_array_equal(turned[keep], base[keep])
    np.testing.assert_array_equal(base[keep], expected[keep])
    assert base[len(xi) - 41] == -1  # the last loop's centre: the test sees insides


# --------------------------------------------------------------------------- ragged meshes
@st.composite
def mesh_cohorts(draw):
    """1 to 4 small triangle meshes of different sizes (3 to 30 points, 1 to 40 triangles with
    three distinct corners, unreferenced points allowed) with the same point and cell fields
    of several dtypes and a string and a numeric field_data entry."""
    ids = draw(st.lists(st.text(min_size=1, max_size=8), min_size=1, max_size=4, unique=True))
    out = {}
    for sid in ids:
        rng = np.random.default_rng(draw(seeds))
        n = draw(st.integers(3, 30))
        f = draw(st.integers(1, 40))
        pts = rng.normal(scale=50.0, size=(n, 3))
        tri = np.stack([rng.choice(n, 3, replace=False) for _ in range(f)])
        m = pv.PolyData.from_regular_faces(pts, tri)
        m.point_data["gsdf"] = rng.normal(scale=20.0, size=n)
        m.point_data["membership"] = rng.integers(-1, 2, n).astype(np.int8)
        m.point_data["Normals"] = rng.normal(size=(n, 3)).astype(np.float32)
        m.cell_data["label"] = rng.integers(0, 5, f).astype(np.int32)
        # VTK's string arrays are ASCII (pyvista refuses other text before our code sees it)
        m.field_data["source"] = draw(st.text(st.characters(codec="ascii"), max_size=12))
        m.field_data["origin"] = rng.normal(size=3)
        out[sid] = m
    return out


@settings(max_examples=20, deadline=None)
@given(mesh_cohorts())
def test_ragged_dataset_round_trip(meshes):
    """dataset_to_meshes(meshes_to_dataset(m)) gives the same samples in order, points
    (float64, bit-exact), triangles, point and cell fields (values and dtypes) and field_data."""
    back = dataset_to_meshes(meshes_to_dataset(meshes))
    assert list(back) == list(meshes)
    for sid, m in meshes.items():
        r = back[sid]
        np.testing.assert_array_equal(np.asarray(r.points), np.asarray(m.points))
        np.testing.assert_array_equal(faces_array(r), faces_array(m))
        for data, got in ((m.point_data, r.point_data), (m.cell_data, r.cell_data)):
            assert sorted(got.keys()) == sorted(data.keys())
            for name in sorted(data.keys()):
                assert got[name].dtype == data[name].dtype, name
                np.testing.assert_array_equal(got[name], data[name])
        assert r.field_data["source"] == m.field_data["source"]
        np.testing.assert_array_equal(r.field_data["origin"], m.field_data["origin"])


# --------------------------------------------------------------------------- canonical JSON
finite_floats = st.floats(allow_nan=False, allow_infinity=False)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | finite_floats | st.text(max_size=10),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5)
    ),
    max_leaves=30,
)


def _reordered(value, rnd):
    """The same value with every dict's insertion order shuffled."""
    if isinstance(value, dict):
        items = list(value.items())
        rnd.shuffle(items)
        return {k: _reordered(v, rnd) for k, v in items}
    if isinstance(value, list):
        return [_reordered(v, rnd) for v in value]
    return value


def _identical(a, b) -> bool:
    """Equal with the same types everywhere and floats equal bit for bit (0.0 is not -0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, list):
        return len(a) == len(b) and all(_identical(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_identical(a[k], b[k]) for k in a)
    return a == b


@settings(max_examples=100, deadline=None)
@given(json_values, st.randoms(use_true_random=False), st.sampled_from([None, 1, 2]))
def test_canonical_json_is_order_free_and_round_trips(value, rnd, indent):
    """The same content in any key order gives the same text; json.loads gives the value back
    with every type kept and every float bit-exact (shortest repr)."""
    text = canonical_json(value, indent=indent)
    assert canonical_json(_reordered(value, rnd), indent=indent) == text
    assert _identical(json.loads(text), value)


@settings(max_examples=50, deadline=None)
@given(
    json_values,
    st.sampled_from([math.nan, math.inf, -math.inf]),
    st.sampled_from(["leaf", "list", "dict"]),
)
def test_canonical_json_refuses_nan_and_infinity(value, bad, where):
    """A NaN or an infinity anywhere (alone, in a list, in a dict) is a ValueError that says
    NaN/inf are not allowed, never the text NaN or Infinity (which is not JSON)."""
    obj = {"leaf": bad, "list": [value, bad], "dict": {"ok": value, "bad": bad}}[where]
    try:
        text = canonical_json(obj)
    except ValueError as e:
        assert "NaN/inf are not allowed" in str(e)
    else:
        raise AssertionError(f"canonical_json wrote {text!r}")


@settings(max_examples=50, deadline=None)
@given(st.lists(finite_floats, min_size=1, max_size=6))
def test_canonical_json_writes_numpy_as_python(values):
    """numpy arrays and scalars (float64, float32, int64, bool) give the text of their Python
    equivalents."""
    a = np.array(values)
    f32 = np.float32(values[0]) if abs(values[0]) < 3e38 else np.float32(1.5)
    obj = {"a": a, "f64": a[0], "f32": f32, "i": np.int64(len(values)), "b": np.bool_(True)}
    py = {"a": a.tolist(), "f64": float(a[0]), "f32": float(f32), "i": len(values), "b": True}
    assert canonical_json(obj) == canonical_json(py)
