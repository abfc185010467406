"""The whole-aorta model: PCA over the parent grid (x, y, z, GSDF) with the head vessels' points
(x, y, z, radius) as a second block. Analytic cohorts whose factors are known: one moves only
the parent, one only the vessels."""

from __future__ import annotations

import numpy as np
import pytest

from ssm_lib.shape.evaluation import BLOCKS, block_errors, block_evaluation
from ssm_lib.shape.model import ShapeModel

N_PARENT, K = 60, 8  # parent rows; points per vessel (one vessel)


def cohort(n=12, seed=0):
    """Parents: a ring of radius 10 + a (factor a); the vessel: a straight line along z of
    length 30 + b from the ring's first point, radius 3 + 0.1 b (factor b); a and b drawn
    independently."""
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 1.0, n)
    b = rng.normal(0, 3.0, n)
    t = np.linspace(0, 2 * np.pi, N_PARENT, endpoint=False)
    shapes = np.zeros((n, N_PARENT + K, 4))
    for i in range(n):
        r = 10 + a[i]
        shapes[i, :N_PARENT, 0] = r * np.cos(t)
        shapes[i, :N_PARENT, 1] = r * np.sin(t)
        shapes[i, :N_PARENT, 3] = np.sin(t)  # a GSDF that does not vary
        s = np.linspace(0, 30 + b[i], K)
        shapes[i, N_PARENT:, 0] = r  # leaves the ring's first point along z
        shapes[i, N_PARENT:, 2] = s
        shapes[i, N_PARENT:, 3] = 3 + 0.1 * b[i]
    return shapes, a, b


def test_all_modes_rebuild_both_blocks_exactly():
    """With every mode each training shape comes back (1e-9 mm) in both blocks, every block's
    variance is explained, and the reconstruction errors per block are 0."""
    x, _, _ = cohort()
    m = ShapeModel(vessel_points=K).fit(x)
    assert m.n_parent_ == N_PARENT and m.weight_.shape == (N_PARENT + K, 4)
    np.testing.assert_allclose(m.reconstruct(x), x, atol=1e-9)
    ev = block_evaluation(m, x)
    assert ev["block"].values.tolist() == list(BLOCKS)
    np.testing.assert_allclose(ev["variance_explained"].values[-1], 1.0, atol=1e-9)
    np.testing.assert_allclose(ev["reconstruction"].values[-1], 0.0, atol=1e-9)
    assert (ev["variance_explained"].values[0] == 0).all()  # the mean explains nothing


def test_the_weights_decide_which_factor_leads():
    """The vessel factor (sd 3 mm in length) and the parent factor (sd 1 mm in radius, over 60
    points) compete for mode 1: with vessel_weight 0.1 the parent leads (mode 1 explains the
    parent block, not the vessels); with vessel_weight 10 the vessels lead. Mode 1's scores
    follow the leading factor (|r| > 0.99)."""
    x, a, b = cohort()
    low = ShapeModel(vessel_points=K, vessel_weight=0.1, radius_weight=0.1).fit(x)
    high = ShapeModel(vessel_points=K, vessel_weight=10.0, radius_weight=10.0).fit(x)
    assert abs(np.corrcoef(low.scores_[:, 0], a)[0, 1]) > 0.99
    assert abs(np.corrcoef(high.scores_[:, 0], b)[0, 1]) > 0.99
    ev_low, ev_high = block_evaluation(low, x), block_evaluation(high, x)
    assert ev_low["variance_explained"].sel(n_modes=1, block="parent") > 0.99
    # the vessel's base sits on the ring, so a moves it too: about 8 of its 34 mm^2 of variance
    # (8 points x sd 1 mm), the rest b's (sum over the points of (j/7)^2 x 9 mm^2)
    assert 0.65 < ev_high["variance_explained"].sel(n_modes=1, block="vessel_centerline") < 0.95
    assert ev_high["variance_explained"].sel(n_modes=1, block="parent") < 0.05
    assert ev_low["variance_explained"].sel(n_modes=1, block="vessel_centerline") < 0.35
    # results are in mm whatever the weights: the same cohort, the same all-mode reconstruction
    np.testing.assert_allclose(high.reconstruct(x), x, atol=1e-9)


def test_leave_one_out_per_block():
    """Two independent factors: a model of the others with 2 modes describes a left-out shape
    in both blocks (the factors are linear in the shapes: error 1e-6 mm); with 1 mode it misses
    one of them."""
    x, _, _ = cohort(n=10)
    ev = block_evaluation(ShapeModel(vessel_points=K).fit(x), x)
    gen = ev["generalization"]
    assert np.isnan(gen.sel(n_modes=0)).all()
    assert float(gen.sel(n_modes=2).max()) < 1e-6
    assert float(gen.sel(n_modes=1).max()) > 0.1


def test_a_model_keeps_its_blocks_through_its_dataset():
    """to_dataset / from_dataset: the vessel rows, their weights and the transforms survive."""
    x, _, _ = cohort()
    m = ShapeModel(vessel_points=K, vessel_weight=2.0, radius_weight=0.5).fit(x)
    back = ShapeModel.from_dataset(m.to_dataset([f"s{i}" for i in range(len(x))]))
    assert back.vessel_points == K and back.n_parent_ == N_PARENT
    np.testing.assert_allclose(back.weight_, m.weight_)
    np.testing.assert_allclose(back.transform(x), m.transform(x), atol=1e-9)


def test_block_errors_and_bad_parameters():
    """block_errors measures each block on its own rows; a vessel block as large as the shape
    or a weight of 0 is refused with the parameter's name."""
    x, _, _ = cohort(n=3)
    y = x.copy()
    y[:, :N_PARENT, 0] += 1.0
    y[:, N_PARENT:, 3] += 0.5
    np.testing.assert_allclose(block_errors(N_PARENT, y, x), [[1.0, 0.0, 0.5]] * 3)
    assert np.isnan(block_errors(N_PARENT + K, y, x)[:, 1:]).all()
    with pytest.raises(ValueError, match="vessel_points"):
        ShapeModel(vessel_points=N_PARENT + K).fit(x)
    with pytest.raises(ValueError, match="radius_weight"):
        ShapeModel(vessel_points=K, radius_weight=0).fit(x)


def test_the_explorer_page_carries_the_vessels():
    """A whole-aorta model's page data: the surface is the parent grid's rows only, and the
    vessels' mean and per-mode basis (1 sd, mm) are there per slot, so mean + 1 sd of mode 1
    gives the model's own shape at +1 sd on the vessel rows."""
    from ssm_lib.io.dataset import Dense
    from ssm_lib.pipeline.steps.pca import Shapes, model_dataset
    from ssm_lib.viz.explorer import explorer_data, explorer_html

    x, _, _ = cohort()
    faces = np.array([[i, (i + 1) % N_PARENT, (i + 2) % N_PARENT] for i in range(N_PARENT)])
    dense = Dense(
        x[:, :N_PARENT], [f"s{i}" for i in range(len(x))], ["x", "y", "z", "gsdf"], {}, faces, {}
    )
    shapes = Shapes(x, dense.sample_ids, N_PARENT, ["LSA"], K, {})
    m = ShapeModel(vessel_points=K, vessel_weight=2.0).fit(x)
    ds = model_dataset(m, dense, {"n_xi": 1, "n_eta": 1}, {}, shapes)
    data = explorer_data(ds, n_modes=2)
    assert data["n_vertex"] == N_PARENT
    v = data["vessels"]
    assert v["slots"] == ["LSA"] and v["k"] == K
    plus = np.asarray(v["mean"]) + np.asarray(v["basis"][0])
    np.testing.assert_allclose(plus.reshape(K, 4), m.generate([1.0])[N_PARENT:], atol=2e-3)
    assert '"name":"LSA"' in explorer_html(ds, n_modes=2).replace(" ", "")


def test_one_leave_one_out_serves_the_curve_and_the_blocks():
    """The leave-one-out errors computed once (loo_errors) give the same generalization curve
    as the mean point distance over every row of each left-out reconstruction (1e-12 mm: the
    blocks' means weighted by their rows), and the same block evaluation as computing it
    again; a loo of other left-out shapes is not reused."""
    from ssm_lib.shape.evaluation import _loo_reconstructions, generalization, loo_errors
    from ssm_lib.shape.model import point_distance

    x, _, _ = cohort(n=10, seed=3)
    m = ShapeModel(vessel_points=K, vessel_weight=0.5).fit(x)
    loo = loo_errors(x, 5, m, [1, 4, 7])
    direct = np.zeros((3, 5))
    for row, k, shape, truth in _loo_reconstructions(x, m, 5, [1, 4, 7]):
        direct[row, k] = point_distance(shape, truth).mean()
    gen = generalization(x, 5, model=m, samples=[1, 4, 7], loo=loo)
    np.testing.assert_allclose(gen.values, direct, atol=1e-12)
    shared = block_evaluation(m, x, max_modes=5, samples=[1, 4, 7], loo=loo)
    again = block_evaluation(m, x, max_modes=5, samples=[1, 4, 7])
    assert shared.identical(again)
    other = generalization(x, 5, model=m, samples=[0, 2], loo=loo)
    assert other.values.shape == (2, 5)
