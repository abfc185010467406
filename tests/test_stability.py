"""Mode stability on a cohort of known structure: two strong directions, then noise."""

from __future__ import annotations

import numpy as np

import ssm_lib.shape.model as model_module
from ssm_lib.shape.model import ShapeModel, WeightedRows
from ssm_lib.shape.stability import broken_stick, match_modes, mode_stability


def _cohort(n=30, v=200, seed=0):
    """n shapes (v, 4): 10 a u + 5 b w + noise (sd 0.05 per coordinate), u and w
    two fixed orthonormal directions, a and b standard normal: modes 1 and 2 are u and w."""
    rng = np.random.default_rng(seed)
    d = v * 4
    q, _ = np.linalg.qr(rng.normal(size=(d, 2)))
    a, b = rng.normal(size=(2, n))
    x = 10.0 * np.outer(a, q[:, 0]) + 5.0 * np.outer(b, q[:, 1]) + 0.05 * rng.normal(size=(n, d))
    return x.reshape(n, v, 4), q.T


def test_two_strong_modes_are_stable_and_counted():
    """The two planted directions come back within 5 degrees in the bootstrap median and
    within 10 degrees at every leave-one-out refit; the noise modes wander (median above 30
    degrees); the broken stick and the parallel analysis both count exactly 2 modes."""
    x, truth = _cohort()
    model = ShapeModel(gsdf_weight=1.0).fit(x)
    full = np.asarray(model.components_).reshape(model.n_components_, -1)[:2]
    assert match_modes(truth, full / np.linalg.norm(full, axis=1, keepdims=True)).max() < 5.0
    st = mode_stability(model, x, n_modes=5, n_boot=100, n_parallel=30)
    assert np.median(st.bootstrap[:, :2], axis=0).max() < 5.0
    assert st.loo[:, :2].max() < 10.0
    assert np.median(st.bootstrap[:, 2:], axis=0).min() > 30.0
    assert st.n_broken_stick == 2 and st.n_parallel == 2


def test_match_modes_is_blind_to_sign_and_order():
    """A permuted, sign-flipped copy of an orthonormal set matches at 0 degrees; a missing
    mode gets 90."""
    q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(50, 4)))
    ref = q.T
    other = np.array([-ref[2], ref[0], ref[3]])
    assert np.allclose(match_modes(ref, other), [0, 90, 0, 0], atol=1e-4)


def test_broken_stick_sums_to_one_and_decreases():
    """(1/p) sum_{i>=k} 1/i: the shares sum to 1 and decrease; the first of 2 is 3/4."""
    b = broken_stick(10)
    assert np.isclose(b.sum(), 1.0) and np.all(np.diff(b) < 0)
    assert np.isclose(broken_stick(2)[0], 0.75)


def test_a_refit_from_the_gram_matrix_is_the_fit_of_the_resample():
    """A bootstrap or leave-one-out refit taken from the Gram matrix of all shapes (computed
    once) gives the directions and variance ratios of fitting the resampled rows themselves
    (repeated rows included), up to each direction's sign, within 1e-9."""
    from ssm_lib.shape.stability import _pca_rows

    rng = np.random.default_rng(3)
    rows = WeightedRows(rng.normal(size=(12, 125, 4)), np.linspace(3, 0.1, 500).reshape(125, 4))
    flat = rows.columns(slice(None))
    gram = rows.gram()
    for idx in (rng.integers(0, 12, 12), np.r_[0:4, 5:12]):
        a = flat[idx] - flat[idx].mean(axis=0)
        var, u = np.linalg.eigh(a @ a.T)
        order = np.argsort(var)[::-1]
        v = (a.T @ u[:, order[:4]]).T
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        got, ratios = _pca_rows(rows, idx, 4, gram)
        np.testing.assert_allclose(np.abs(np.sum(got * v, axis=1)), 1.0, atol=1e-9)
        var = var[order]
        keep = var > 1e-10 * var[0]
        np.testing.assert_allclose(ratios, var[keep] / var[keep].sum(), atol=1e-9)


def test_weighted_rows_are_the_weighted_matrix_without_making_it(monkeypatch):
    """WeightedRows' products (Gram matrix over column blocks, a row, the column sums, A^T c)
    equal those of the weighted matrix A = X * w made whole, within 1e-12 relative, with
    blocks smaller than the matrix; its rows are a view of X, not a copy."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(9, 70, 4))
    w = rng.uniform(0.5, 2.0, (70, 4))
    a = (x * w).reshape(9, -1)
    rows = WeightedRows(x, w)
    monkeypatch.setattr(model_module, "BLOCK_BYTES", 8 * 9 * 50)  # 50 columns: 6 blocks of 280
    assert np.shares_memory(rows.x, x)
    np.testing.assert_allclose(rows.gram(), a @ a.T, rtol=1e-12)
    np.testing.assert_allclose(rows.row(4), a[4], rtol=1e-12)
    np.testing.assert_allclose(rows.column_sum(), a.sum(axis=0), rtol=1e-12)
    c = rng.normal(size=(9, 3))
    np.testing.assert_allclose(rows.t_dot(c), a.T @ c, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.t_dot(c[:, 0]), a.T @ c[:, 0], rtol=1e-12, atol=1e-12)


def test_the_leave_one_outs_gram_matrix_serves_the_stability():
    """The pca stage computes the weighted shapes' Gram matrix once: the one loo_errors
    returns is the one mode_stability would compute (to rounding), and mode_stability given it
    gives the same angles; a Gram matrix of another cohort's size is refused."""
    import pytest

    from ssm_lib.shape.evaluation import loo_errors

    x, _ = _cohort(n=20)
    model = ShapeModel().fit(x)
    loo = loo_errors(x, 5, model)
    np.testing.assert_allclose(
        loo.gram, WeightedRows(x, model.weight_).gram(), rtol=1e-12, atol=1e-9
    )
    a = mode_stability(model, x, n_modes=3, n_boot=20, n_parallel=5, random_state=1)
    b = mode_stability(model, x, n_modes=3, n_boot=20, n_parallel=5, random_state=1, gram=loo.gram)
    np.testing.assert_allclose(b.bootstrap, a.bootstrap, atol=1e-9)
    np.testing.assert_allclose(b.loo, a.loo, atol=1e-9)
    with pytest.raises(ValueError, match="Gram matrix"):
        mode_stability(model, x, n_modes=3, n_boot=2, gram=loo.gram[:-1, :-1])
