"""ShapeModel's scikit-learn manners: clone, parameters, not-fitted errors, fit returns self.

scikit-learn's ``check_estimator`` feeds 2-D matrices (n_samples, n_features), and a shape model
takes 3-D shapes (n_samples, n_vertices, 4), so only the checks that need no data, or take any
estimator, run here as they are; the others are written out below on a small random cohort.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.utils import estimator_checks as ec
from sklearn.utils.validation import check_is_fitted

from ssm_lib.shape.model import ShapeModel

PARAMS = {
    "n_components": 3,
    "gsdf_weight": 0.5,
    "svd_solver": "full",
    "random_state": 7,
    "vessel_points": 0,
    "vessel_weight": 2.0,
    "radius_weight": 0.5,
    "copy": True,  # fit on a copy: X is left as it was (copy=False: tests/test_model.py)
}


def small_cohort(n=8, v=10, seed=0):
    """n random shapes (n, v, 4): x, y, z and a GSDF column (mm); no structure is needed."""
    return np.random.default_rng(seed).normal(scale=10.0, size=(n, v, 4))


@pytest.mark.parametrize(
    "check",
    [
        ec.check_estimator_cloneable,
        ec.check_estimator_repr,
        ec.check_no_attributes_set_in_init,
        ec.check_parameters_default_constructible,
        ec.check_get_params_invariance,
        ec.check_set_params,
        ec.check_do_not_raise_errors_in_init_or_set_params,
    ],
    ids=lambda c: c.__name__,
)
def test_sklearn_checks_that_need_no_data(check):
    """scikit-learn's own checks of the constructor, get_params/set_params, repr and clone."""
    check("ShapeModel", ShapeModel(**PARAMS))


def test_clone_gives_an_unfitted_estimator_with_equal_parameters():
    """clone of a fitted model has the same parameters and no learned state; the clone fits to
    the same model."""
    x = small_cohort()
    fitted = ShapeModel(**PARAMS).fit(x)
    copy = clone(fitted)
    assert copy is not fitted
    assert copy.get_params() == fitted.get_params() == PARAMS
    assert not [k for k in vars(copy) if k.endswith("_")]
    with pytest.raises(NotFittedError):
        check_is_fitted(copy)
    copy.fit(x)
    np.testing.assert_array_equal(copy.components_, fitted.components_)
    np.testing.assert_array_equal(copy.mean_, fitted.mean_)


@pytest.mark.parametrize(
    "method, arg",
    [
        ("transform", small_cohort()),
        ("inverse_transform", np.zeros((1, 2))),
        ("generate", np.zeros(2)),
        ("project", small_cohort()),
        ("reconstruct", small_cohort()),
        ("to_dataset", [f"s{i}" for i in range(8)]),
    ],
)
def test_using_an_unfitted_model_raises_not_fitted_error(method, arg):
    """Every method that needs the learned arrays says the model is not fitted (sklearn's
    NotFittedError, a ValueError and an AttributeError), not some other error."""
    with pytest.raises(NotFittedError, match="not fitted"):
        getattr(ShapeModel(), method)(arg)


def test_fit_returns_self_and_keeps_parameters_and_input():
    """fit returns the estimator itself, changes none of its parameters and does not write into
    X (PCA is told copy=False, on a weighted copy)."""
    x = small_cohort()
    before = x.copy()
    m = ShapeModel(**PARAMS)
    assert m.fit(x) is m
    assert m.get_params() == PARAMS
    np.testing.assert_array_equal(x, before)
    check_is_fitted(m)


def test_fit_is_idempotent_and_seeded():
    """Fitting twice on the same data gives the same model, the randomized solver included
    (its randomness comes from random_state)."""
    x = small_cohort(n=12, v=30)
    for solver in ("full", "randomized"):
        m = ShapeModel(n_components=4, svd_solver=solver, random_state=3)
        first = m.fit(x).components_.copy()
        np.testing.assert_allclose(m.fit(x).components_, first, rtol=0, atol=1e-12)
        again = ShapeModel(n_components=4, svd_solver=solver, random_state=3).fit(x)
        np.testing.assert_allclose(again.components_, first, rtol=0, atol=1e-12)


def test_the_constructor_does_not_validate():
    """As scikit-learn asks, an impossible parameter is accepted by __init__ and set_params and
    refused by fit."""
    m = ShapeModel(gsdf_weight=-1.0)
    m.set_params(n_components=100)
    with pytest.raises(ValueError):
        m.fit(small_cohort())
