"""The shape model: exact reconstruction, orthonormal modes, storage round trip, known factors,
generation, projection, the solver switch and the ShapeWorks evaluation curves."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import xarray as xr
from test_remesh import gsdf_circle, tube_xyz

from ssm_lib.geometry.remesh import grid
from ssm_lib.pipeline.steps.pca import evaluation_dataset
from ssm_lib.shape.align import align_dense
from ssm_lib.shape.evaluation import (
    block_evaluation,
    compactness,
    generalization,
    left_out_subset,
    loo_errors,
    reconstruction_errors,
    specificity,
)
from ssm_lib.shape.model import CONVENTION, ShapeModel

N_XI, N_ETA, LENGTH = 24, 16, 150.0


def factor_cohort(n=20, seed=0):
    """n tubes on a 24 x 16 grid, aligned by GPA, with three factors drawn independently:
    radius (9-13 mm), bend (0.5-1.5 rad) and ostium radius rho (2-10 mm: the GSDF is the circle
    around (xi, eta) = (0.5, 0.5) in the plane unrolled at a fixed 10 mm radius, so the ostium
    sits at the same grid place whatever the tube's radius). The draws are then made exactly
    uncorrelated in the sample (QR against a column of ones): PCA scores are uncorrelated, so two
    factors correlated by chance in 20 draws could not each match their own mode.
    Returns (X (n, v, 4), factors dict)."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, 3))
    q = np.linalg.qr(np.c_[np.ones(n), z])[0][:, 1:]
    q *= np.sign(np.sum(q * z, axis=0))
    q /= np.abs(q).max(axis=0)
    ranges = {"radius": (9.0, 13.0), "bend": (0.5, 1.5), "rho": (2.0, 10.0)}
    f = {
        name: (lo + hi) / 2 + q[:, i] * (hi - lo) / 2
        for i, (name, (lo, hi)) in enumerate(ranges.items())
    }
    g = grid(N_XI, N_ETA)
    x = np.stack(
        [
            np.c_[
                tube_xyz(g.xi, g.eta, f["radius"][i], f["bend"][i], LENGTH),
                gsdf_circle(g.xi, g.eta, 10.0, LENGTH, rho=f["rho"][i]),
            ]
            for i in range(n)
        ]
    )
    return align_dense(x)[0], f


@pytest.fixture(scope="module")
def cohort():
    return factor_cohort()


def test_all_modes_reconstruct_the_input_exactly(cohort):
    """With all n - 1 modes, transform then inverse_transform returns the aligned input to 1e-8
    relative (the centred data lie in the span of the modes), GSDF included and un-weighted."""
    x, _ = cohort
    for w in (1.0, 3.0):
        m = ShapeModel(gsdf_weight=w).fit(x)
        assert m.n_components_ == len(x) - 1
        rec = m.inverse_transform(m.transform(x))
        assert np.abs(rec - x).max() < 1e-8 * np.abs(x).max()
        assert np.abs(m.reconstruct(x) - x).max() < 1e-8 * np.abs(x).max()


def test_components_orthonormal_and_variances_sorted(cohort):
    """Flattened modes (vertex-major, then feature) are orthonormal to 1e-10; explained variance
    ratios are positive, sorted, sum to at most 1 (to 1 with all modes); explained_variance_ is
    the ddof=1 variance of the training scores, which have zero mean."""
    x, _ = cohort
    m = ShapeModel().fit(x)
    c = m.components_.reshape(m.n_components_, -1)
    assert np.abs(c @ c.T - np.eye(m.n_components_)).max() < 1e-10
    r = m.explained_variance_ratio_
    assert np.all(r > 0) and np.all(np.diff(r) <= 0)
    assert r.sum() <= 1 + 1e-12 and r.sum() == pytest.approx(1.0, abs=1e-10)
    assert np.allclose(m.scores_.var(axis=0, ddof=1), m.explained_variance_, rtol=1e-8)
    assert np.abs(m.scores_.mean(axis=0)).max() < 1e-8 * np.sqrt(m.explained_variance_[0])
    assert np.allclose(m.singular_values_**2 / (len(x) - 1), m.explained_variance_)
    k3 = ShapeModel(n_components=3).fit(x)
    assert np.allclose(k3.explained_variance_, m.explained_variance_[:3])
    assert k3.explained_variance_ratio_.sum() < 1


def test_gsdf_weight_scales_the_gsdf_in_the_pca():
    """The GSDF column is multiplied by gsdf_weight: on a cohort where only the GSDF varies the
    variance of the single mode is w^2 times that with weight 1 (to 1e-10), the mode is
    (0, 0, 0, 1)-shaped, and the generated shapes come back in mm whatever the weight."""
    x, _ = factor_cohort(6)
    x[..., :3] = x[0, :, :3]
    m1 = ShapeModel(n_components=1).fit(x)
    m3 = ShapeModel(n_components=1, gsdf_weight=3.0).fit(x)
    assert m3.explained_variance_[0] == pytest.approx(9 * m1.explained_variance_[0], rel=1e-10)
    assert np.abs(m3.components_[0, :, :3]).max() < 1e-10
    assert np.allclose(m3.feature_weight_, [1, 1, 1, 3])
    assert np.abs(m3.generate([1.0]) - m1.generate([1.0])).max() < 1e-9
    with pytest.raises(ValueError):
        ShapeModel(gsdf_weight=0.0).fit(x)


def test_dataset_layout_and_round_trip(cohort, tmp_path):
    """to_dataset has the agreed layout (coords mode 1..k, sample, vertex, feature, xi/eta;
    vars mean, components, explained_variance(_ratio), singular_values, scores, feature_weight,
    grid_faces; attrs gsdf_weight, n_samples, svd_solver, convention), and a model read back
    from netCDF (from_dataset) transforms, reconstructs and generates bit-identically."""
    x, _ = cohort
    m = ShapeModel(n_components=5, gsdf_weight=2.0).fit(x)
    g = grid(N_XI, N_ETA)
    ids = [f"synth_{i:03d}" for i in range(len(x))]
    ds = m.to_dataset(ids, xi=g.xi, eta=g.eta, grid_faces=g.faces, attrs={"lineage": {"a": 1}})
    assert ds["mode"].values.tolist() == [1, 2, 3, 4, 5]
    assert list(ds["feature"].values) == ["x", "y", "z", "gsdf"]
    assert list(ds["sample"].values) == ids
    assert ds["mean"].dims == ("vertex", "feature")
    assert ds["components"].dims == ("mode", "vertex", "feature")
    for name in ("explained_variance", "explained_variance_ratio", "singular_values"):
        assert ds[name].dims == ("mode",)
    assert ds["scores"].dims == ("sample", "mode")
    assert ds["feature_weight"].values.tolist() == [1.0, 1.0, 1.0, 2.0]
    assert ds["grid_faces"].dims == ("face", "corner") and ds["grid_faces"].dtype == np.int32
    assert ds["xi"].dims == ("vertex",) and ds["eta"].dims == ("vertex",)
    assert ds.attrs["gsdf_weight"] == 2.0 and ds.attrs["n_samples"] == 20
    assert ds.attrs["svd_solver"] == "auto" and ds.attrs["convention"] == CONVENTION
    assert "c * sqrt(explained_variance" in CONVENTION and "/ w" in CONVENTION
    ds.to_netcdf(tmp_path / "model.nc")
    with xr.open_dataset(tmp_path / "model.nc") as back:
        m2 = ShapeModel.from_dataset(back.load())
    assert np.array_equal(m2.transform(x), m.transform(x))
    s = m.transform(x[:3])
    assert np.array_equal(m2.inverse_transform(s), m.inverse_transform(s))
    assert np.array_equal(m2.generate([[1.0, -2.0]]), m.generate([[1.0, -2.0]]))
    assert np.array_equal(m2.scores_, m.scores_)
    assert m2.get_params() == m.get_params()
    with pytest.raises(ValueError):
        m.to_dataset(ids[:3])


def test_known_factors_map_to_the_first_modes(cohort):
    """On 20 tubes whose radius, bend and ostium radius were drawn independently (and
    decorrelated), each factor correlates with a different one of the first three modes' scores
    at |r| >= 0.9 (0.997 or more over seeds 0-19 when this was written)."""
    x, f = cohort
    m = ShapeModel().fit(x)
    best = {}
    for name, vals in f.items():
        r = [abs(np.corrcoef(vals, m.scores_[:, k])[0, 1]) for k in range(3)]
        best[name] = (int(np.argmax(r)), max(r))
    assert all(r >= 0.9 for _, r in best.values()), best
    assert len({k for k, _ in best.values()}) == 3, best


def test_generate_in_standard_deviations(cohort):
    """generate: zero weights give the mean; weight c on mode 1 is the mean plus
    c sqrt(variance_1) times mode 1, un-weighted per feature; (m, j) weights give m shapes; a
    weight past 3 sd warns and 3 sd does not."""
    x, _ = cohort
    m = ShapeModel(gsdf_weight=2.0).fit(x)
    assert np.abs(m.generate(np.zeros(m.n_components_)) - m.mean_).max() < 1e-12
    c = 1.5
    want = m.mean_ + c * np.sqrt(m.explained_variance_[0]) * m.components_[0] / [1, 1, 1, 2.0]
    assert np.abs(m.generate([c]) - want).max() < 1e-10
    assert m.generate(np.zeros((4, 2))).shape == (4, x.shape[1], 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.generate([3.0, -3.0])
    with pytest.warns(UserWarning, match="3 standard deviations"):
        m.generate([0.0, 3.5])
    with pytest.raises(ValueError):
        m.generate(np.zeros(m.n_components_ + 1))


def test_project_places_a_shape_in_the_cohort(cohort):
    """project: scores equal transform; the training z-scores have unit variance per mode (ddof
    1, modes above round-off); the mean shape has Mahalanobis distance 0; training shapes have no residual with all
    modes; a shape outside the cohort (radius 30 mm) lies farther (Mahalanobis) than any
    training shape."""
    x, _ = cohort
    m = ShapeModel().fit(x)
    p = m.project(x)
    assert np.array_equal(p.scores, m.transform(x))
    real = m.explained_variance_ > 1e-8 * m.explained_variance_[0]  # not round-off modes
    assert np.allclose(p.z_scores[:, real].var(axis=0, ddof=1), 1.0)
    assert m.project(m.mean_[None]).mahalanobis[0] < 1e-8
    assert p.residual.max() < 1e-8
    g = grid(N_XI, N_ETA)
    odd = np.c_[tube_xyz(g.xi, g.eta, 30.0, 1.0, LENGTH), gsdf_circle(g.xi, g.eta, 30.0, LENGTH)]
    odd[:, :3] -= odd[:, :3].mean(0)
    po = m.project(odd[None])
    assert po.mahalanobis[0] > p.mahalanobis.max()


def test_auto_solver_randomized_when_large_within_a_tenth_of_a_percent():
    """'auto' uses the full SVD on a small cohort and the randomized one when both dimensions
    pass 500; on 600 low-rank + noise shapes of 150 vertices the kept modes' variances are within 0.1 % of the full SVD's
    (each of the 5 signal modes, and in total), and so are the components (|cos| > 0.999)."""
    x, _ = factor_cohort(6)
    assert ShapeModel().fit(x).svd_solver_ == "full"
    rng = np.random.default_rng(0)
    n, v, k = 600, 150, 5
    basis = np.linalg.qr(rng.standard_normal((v * 4, k)))[0].T
    data = (rng.standard_normal((n, k)) * [40, 20, 10, 5, 3]) @ basis
    data = (data + 0.05 * rng.standard_normal((n, v * 4))).reshape(n, v, 4)
    auto = ShapeModel(n_components=k).fit(data)
    full = ShapeModel(n_components=k, svd_solver="full").fit(data)
    assert auto.svd_solver_ == "randomized" and full.svd_solver_ == "full"
    rel = np.abs(auto.explained_variance_ / full.explained_variance_ - 1)
    assert rel.max() < 1e-3
    assert abs(auto.explained_variance_.sum() / full.explained_variance_.sum() - 1) < 1e-3
    cos = np.abs(np.sum(auto.components_ * full.components_, axis=(1, 2)))
    assert cos.min() > 0.999


def test_compactness_generalization_specificity(cohort):
    """Compactness is the cumulative variance ratio (non-decreasing, ending at the total kept);
    leave-one-out generalization (mm) is non-increasing with modes within 1 % of its first value
    and falls by a factor of 5 from 1 to all modes; specificity is finite and positive, with one
    value per generated shape and mode count."""
    x, _ = cohort
    m = ShapeModel().fit(x)
    comp = compactness(m)
    assert np.all(np.diff(comp) >= 0) and comp[-1] == pytest.approx(1.0, abs=1e-10)
    gen = generalization(x, max_modes=8)
    assert gen.n_modes.tolist() == list(range(1, 9)) and gen.values.shape == (20, 8)
    assert np.all(np.diff(gen.mean) <= 0.01 * gen.mean[0])
    assert gen.mean[-1] < gen.mean[0] / 5
    spec = specificity(m, x, n_modes=[1, 2, 4], n_samples=50, random_state=0)
    assert spec.values.shape == (50, 3)
    assert np.all(np.isfinite(spec.mean)) and np.all(spec.mean > 0)
    again = specificity(m, x, n_modes=[1, 2, 4], n_samples=50, random_state=0)
    assert np.array_equal(again.values, spec.values)


def test_evaluation_dataset(cohort):
    """evaluation_dataset puts compactness, generalization and specificity (with their spreads)
    on one n_modes axis 1..M, equal to the separate functions' curves."""
    x, _ = cohort
    m = ShapeModel().fit(x)
    ds = evaluation_dataset(m, x, max_modes=4, n_samples=20, random_state=1)
    assert ds["n_modes"].values.tolist() == [1, 2, 3, 4]
    assert set(ds.data_vars) == {
        "compactness",
        "generalization",
        "generalization_std",
        "specificity",
        "specificity_std",
    }
    assert np.array_equal(ds["compactness"].values, compactness(m)[:4])
    assert np.allclose(ds["generalization"].values, generalization(x, 4).mean)
    spec = specificity(m, x, [1, 2, 3, 4], n_samples=20, random_state=1)
    assert np.array_equal(ds["specificity"].values, spec.mean)
    assert ds["generalization"].attrs["units"] == "mm"


def test_reconstruction_errors(cohort):
    """Per sample and mode count: with all modes every error is ~0 (points and GSDF < 1e-8 mm,
    ostium contours within 1e-6 mm); the mean shape (0 modes) has positive point and GSDF errors
    and a positive contour distance; errors shrink from 1 to all modes."""
    x, _ = cohort
    m = ShapeModel().fit(x)
    k = m.n_components_
    err = reconstruction_errors(
        m, x[:4], grid(N_XI, N_ETA).faces, [0, 1, k], sample_ids=["a", "b", "c", "d"]
    )
    assert dict(err.sizes) == {"sample": 4, "n_modes": 3}
    assert err["error_mean"].sel(n_modes=k).max() < 1e-8
    assert err["gsdf_error"].sel(n_modes=k).max() < 1e-8
    assert err["ostium_error"].sel(n_modes=k).max() < 1e-6
    for name in ("error_mean", "error_max", "gsdf_error", "ostium_error"):
        assert np.all(err[name].sel(n_modes=0) > 0)
        assert np.all(err[name].sel(n_modes=1) >= err[name].sel(n_modes=k))
    assert np.all(err["error_max"] >= err["error_mean"])


def test_reconstruction_errors_without_ostia():
    """When neither the original nor the reconstruction has a GSDF zero level set the contour
    distance is 0; when only one has, it is inf (documented)."""
    x, _ = factor_cohort(5)
    x[..., 3] = 10.0 + np.arange(5)[:, None]  # no ostium anywhere
    m = ShapeModel().fit(x)
    err = reconstruction_errors(m, x, grid(N_XI, N_ETA).faces, [0, 2])
    assert np.all(err["ostium_error"].values == 0)
    y = x.copy()
    y[0, :10, 3] = -5.0  # an ostium the model cannot make
    err = reconstruction_errors(m, y[:1], grid(N_XI, N_ETA).faces, [0])
    assert np.isinf(err["ostium_error"].values[0, 0])


def test_input_validation(cohort):
    """Wrong shapes and impossible parameters are refused with a clear ValueError."""
    x, _ = cohort
    with pytest.raises(ValueError, match="n_samples, n_vertices, 4"):
        ShapeModel().fit(x[..., :3])
    with pytest.raises(ValueError, match="between 1 and 19"):
        ShapeModel(n_components=20).fit(x)
    m = ShapeModel(n_components=0.9).fit(x)
    assert compactness(m)[-1] >= 0.9 and m.n_components_ < 19
    with pytest.raises(ValueError, match="vertices"):
        m.transform(x[:, :10])


def test_nearest_distance_is_the_differencing_one():
    """The specificity's nearest-shape distance from |a|^2 + |b|^2 - 2 a.b per vertex is the
    mean point distance computed by differencing, within 1e-9 mm, on shapes 100 mm across."""
    from ssm_lib.shape.evaluation import nearest_distance

    rng = np.random.default_rng(3)
    train = 100 * rng.random((7, 500, 3))
    shapes = train[rng.integers(0, 7, 20)] + rng.normal(0, 0.5, (20, 500, 3))
    direct = np.linalg.norm(shapes[:, None] - train[None], axis=-1).mean(axis=-1).min(axis=1)
    np.testing.assert_allclose(nearest_distance(shapes, train), direct, atol=1e-9)
    assert nearest_distance(train, train) == pytest.approx(np.zeros(7), abs=1e-6)


def test_left_out_subset_spreads_over_the_cohort():
    """All shapes up to the limit; beyond it, that many distinct ones from first to last."""
    from ssm_lib.shape.evaluation import left_out_subset

    assert left_out_subset(24, 100) is None and left_out_subset(24, 0) is None
    sub = left_out_subset(1000, 100)
    assert len(sub) == 100 and sub[0] == 0 and sub[-1] == 999
    assert np.all(np.diff(sub) >= 9) and np.all(np.diff(sub) <= 11)


def test_leave_one_out_through_the_gram_matrix_is_the_refit_of_the_others():
    """The leave-one-out reconstructions (generalization, block evaluation) come from the
    Gram matrix of all shapes; they equal fitting the model's parameters on the others with a
    full SVD (weights on the GSDF, the vessel rows and radii included), within 1e-9 mm."""
    from sklearn.base import clone

    from ssm_lib.shape.evaluation import _loo_reconstructions

    rng = np.random.default_rng(0)
    n, v = 14, 300
    basis = rng.normal(size=(5, v * 4))
    x = (rng.normal(size=(n, 5)) @ basis * 3 + rng.normal(size=(n, v * 4)) * 0.1).reshape(n, v, 4)
    base = ShapeModel(
        gsdf_weight=0.5, vessel_points=40, vessel_weight=2.0, radius_weight=3.0, svd_solver="full"
    ).fit(x + 10)
    left, m_max = [0, 5, 13], n - 2
    got = {(r, m): s for r, m, s, _ in _loo_reconstructions(x + 10, base, m_max, left)}
    for row, i in enumerate(left):
        keep = np.r_[0:i, i + 1 : n]
        est = clone(base).set_params(n_components=m_max).fit(x[keep] + 10)
        scores = est.transform(x[i : i + 1] + 10)[0]
        recon = est.mean_ * est.weight_
        for m in range(m_max):
            recon = recon + scores[m] * est.components_[m]
            np.testing.assert_allclose(got[row, m], recon / est.weight_, atol=1e-9, rtol=0)


def test_rms_distances_from_the_scores_are_the_meshes_ones():
    """rms_distances (from the scores, no mesh) equals the root-mean-square point distance
    of the generated meshes to each training shape within 1e-9 mm, with a GSDF weight and
    unequal vertex weights (a vessel block) in the model."""
    from ssm_lib.shape.evaluation import rms_distances

    rng = np.random.default_rng(5)
    n, v = 25, 600
    base = rng.normal(0, 20, (v, 4))
    x = base[None] + rng.normal(0, 1, (n, 1, 1)) * rng.normal(0, 2, (v, 4))[None]
    x = x + rng.normal(0, 0.4, (n, v, 4))
    m = ShapeModel(gsdf_weight=2.0, vessel_points=100, vessel_weight=0.5, radius_weight=3.0)
    m = m.fit(x)
    s = rng.normal(0, 1, (6, 5)) * np.sqrt(m.explained_variance_[:5])
    y = m.inverse_transform(s)[..., :3]
    direct = np.sqrt(((y[:, None] - x[None, ..., :3]) ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(rms_distances(m, x, s), direct, atol=1e-9)


def test_specificity_shortlist_is_exact_with_enough_candidates_and_never_below():
    """The shortlist (nearest among the k nearest by RMS distance) never reports less than the
    exact nearest (it searches a subset), and with k as large as the nearest's RMS rank it is
    the exact value; here 4 of 30 suffice, and 1 candidate differs for some random shapes."""
    rng = np.random.default_rng(0)
    n, v = 30, 800
    base = rng.normal(0, 10, (v, 4))
    x = base[None] + rng.normal(0, 1, (n, 1, 1)) * rng.normal(0, 1, (v, 4))[None]
    x = x + rng.normal(0, 0.3, (n, v, 4))
    m = ShapeModel(gsdf_weight=2.0).fit(x)
    exact = specificity(m, x, range(1, 6), n_samples=100)
    for k in (1, 2, 4, n, n + 5):
        short = specificity(m, x, range(1, 6), n_samples=100, candidates=k)
        assert (short.values >= exact.values - 1e-9).all()
    assert (
        np.abs(specificity(m, x, range(1, 6), 100, candidates=4).values - exact.values).max() < 1e-9
    )
    assert (specificity(m, x, range(1, 6), 100, candidates=1).values > exact.values + 1e-9).any()


def test_the_full_svd_is_sklearns_without_copying_the_cohort():
    """The full-SVD fit factors the centred weighted cohort in place: the mean, singular values
    and sign-fixed vectors are scikit-learn's full-SVD PCA's (to 1e-10), and the numpy memory
    it takes beyond its input is about one cohort (the vectors it returns), where sklearn's
    PCA takes two more (a copy for LAPACK, and temporaries in its sign fix)."""
    import tracemalloc

    from sklearn.decomposition import PCA

    from ssm_lib.shape.model import _centred_svd

    rng = np.random.default_rng(2)
    a = rng.normal(size=(30, 6000)) * np.linspace(5.0, 0.1, 6000) + rng.normal(size=6000)
    ref = PCA(svd_solver="full").fit(a)
    work = a.copy()
    tracemalloc.start()
    mean, s, vt = _centred_svd(work)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1.3 * a.nbytes, peak / a.nbytes
    np.testing.assert_allclose(mean, ref.mean_, atol=1e-12)
    np.testing.assert_allclose(s[:29], ref.singular_values_[:29], rtol=1e-10)  # 30th: null
    np.testing.assert_allclose(vt[:29], ref.components_[:29], atol=1e-10)


def test_a_fit_without_copy_is_the_same_model_and_gives_the_shapes_back(cohort, monkeypatch):
    """copy=False factors the cohort's own array (weighted, centred, then written back from the
    SVD): the modes, variances and mean are bit for bit those of a fit on a copy, the scores
    within 1e-9 mm, and the array holds its shapes again within 1e-9 mm (float64 rounding of
    u s V + mean, on coordinates of ~100 mm). The numpy memory the fit takes beyond its input
    is about one cohort (the modes), where a fit on a copy takes two."""
    import tracemalloc

    X, _ = cohort
    x = np.ascontiguousarray(np.concatenate([X] * 4), dtype=np.float64)  # 4 x the cohort
    x += np.random.default_rng(0).normal(scale=0.5, size=x.shape)  # full rank
    kept = x.copy()
    # blocks (of the scores' transform) a tenth of this cohort, as they are of a real one
    monkeypatch.setattr("ssm_lib.shape.model.BLOCK_BYTES", x.nbytes // 10)
    peaks = {}
    models = {}
    for copy in (True, False):
        tracemalloc.start()
        models[copy] = ShapeModel(gsdf_weight=2.0, copy=copy).fit(x if not copy else kept)
        peaks[copy] = tracemalloc.get_traced_memory()[1] / x.nbytes
        tracemalloc.stop()
    a, b = models[True], models[False]
    assert np.array_equal(a.components_, b.components_)
    assert np.array_equal(a.explained_variance_, b.explained_variance_)
    assert np.array_equal(a.mean_, b.mean_)
    np.testing.assert_allclose(b.scores_, a.scores_, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x, kept, rtol=0, atol=1e-9)
    assert not np.array_equal(x, kept)  # it was the workspace: not bit for bit
    assert peaks[False] < 1.5 < 1.9 < peaks[True], peaks
    # another dtype, or a randomized solver, is fitted on a copy and leaves X as it was
    x32 = kept.astype(np.float32)
    ShapeModel(copy=False).fit(x32)
    assert np.array_equal(x32, kept.astype(np.float32))
    before = kept.copy()
    ShapeModel(n_components=3, svd_solver="randomized", copy=False).fit(kept)
    assert np.array_equal(kept, before)


def test_the_evaluation_takes_float32_shapes_as_they_are(cohort, monkeypatch):
    """The registry stores the aligned shapes to float32's precision, so stage 09 evaluates
    them as float32: leave-one-out, per-block account, specificity and stability give the
    float64 results of the same values (to 1e-9 relative: only the order of sums differs), and
    none of them makes a float64 copy of the cohort: numpy's peak stays below 1.5 float32
    cohorts (measured 1.07, as much as with float64 shapes), where such a copy alone is 2, with
    blocks a tenth of the cohort, as they are of a real one."""
    import tracemalloc

    from ssm_lib.shape.stability import mode_stability

    X, _ = cohort
    rng = np.random.default_rng(1)
    x32 = np.concatenate([X] * 4).astype(np.float32)
    x32 += rng.normal(scale=0.5, size=x32.shape).astype(np.float32)
    x64 = x32.astype(np.float64)  # the same values
    monkeypatch.setattr("ssm_lib.shape.model.BLOCK_BYTES", x32.nbytes // 10)
    model = ShapeModel(gsdf_weight=2.0).fit(x64)
    left = left_out_subset(len(x64), 8)

    def run(x):
        loo = loo_errors(x, 6, model, left)
        return {
            "loo": loo.values,
            "blocks": block_evaluation(model, x, max_modes=6, samples=left, loo=loo)[
                "variance_explained"
            ].values,
            "specificity": specificity(model, x, [1, 3], n_samples=4, candidates=3).values,
            "stability": mode_stability(
                model, x, 3, n_boot=4, n_parallel=2, left_out=left[:3], gram=loo.gram
            ).bootstrap,
        }

    want = run(x64)
    tracemalloc.start()
    got = run(x32)
    peak = tracemalloc.get_traced_memory()[1] / x32.nbytes
    tracemalloc.stop()
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-9, atol=1e-9, err_msg=key)
    assert peak < 1.5, peak
