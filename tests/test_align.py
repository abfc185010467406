"""Generalized Procrustes alignment: known rigid motions applied to tube cohorts are undone."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.transform import Rotation
from test_remesh import gsdf_circle, tube_xyz

from ssm_lib.geometry.remesh import grid
from ssm_lib.pipeline.steps.align import align_dataset
from ssm_lib.pipeline.steps.remesh import remeshed_dataset
from ssm_lib.shape.align import (
    align_dense,
    apply_alignment,
    generalized_procrustes,
    procrustes_distance,
    proper_rotation,
)


def tube_cohort(n=8, seed=0, n_xi=20, n_eta=12):
    """n tubes on the grid (n, v, 4) with radius, bend and ostium varying per sample."""
    rng = np.random.default_rng(seed)
    g = grid(n_xi, n_eta)
    out = []
    for _ in range(n):
        r, bend = rng.uniform(8, 14), rng.uniform(0.3, 1.5)
        xyz = tube_xyz(g.xi, g.eta, r, bend, 150.0)
        gs = gsdf_circle(g.xi, g.eta, r, 150.0, rho=rng.uniform(4, 8))
        out.append(np.c_[xyz, gs])
    return np.stack(out)


def rigid(x, seed):
    """Random proper rotations Q (n, 3, 3) and translations s (n, 3) mm, and x @ Q + s."""
    rng = np.random.default_rng(seed)
    q = Rotation.random(len(x), random_state=seed).as_matrix()
    s = rng.uniform(-100, 100, (len(x), 3))
    return q, s, np.einsum("nvi,nij->nvj", x, q) + s[:, None]


def test_copies_of_one_shape_are_superimposed():
    """Six rigidly moved copies of one tube align onto each other to 1e-8 mm, and the recovered
    motions undo the known ones: R_i = Q_i^T Q_ref (the frame is the reference copy's) and
    aligned_i = shapes_i @ R_i + t_i."""
    base = tube_cohort(1)[0, :, :3]
    q, _, y = rigid(np.repeat(base[None], 6, axis=0), seed=1)
    res = generalized_procrustes(y, random_state=0)
    assert np.abs(res.aligned - res.aligned[0]).max() < 1e-8
    assert np.abs(res.mean - res.aligned[0]).max() < 1e-8
    ref = res.reference
    for i in range(6):
        assert np.abs(res.rotations[i] - q[i].T @ q[ref]).max() < 1e-8
    back = np.einsum("nvi,nij->nvj", y, res.rotations) + res.translations[:, None]
    assert np.abs(back - res.aligned).max() < 1e-8
    assert np.abs(res.aligned.mean(axis=1)).max() < 1e-8  # centred
    assert res.converged and res.n_iter <= 2


def test_known_motion_of_a_varied_cohort_is_recovered():
    """GPA is equivariant: moving each tube of a varied cohort by a known rotation Q_i and
    translation gives the same alignment in the reference's frame, aligned(Y) = aligned(X) @
    Q_ref and R_Y,i = Q_i^T R_X,i Q_ref to 1e-8, with the same iterations."""
    x = tube_cohort(8)[..., :3]
    q, _, y = rigid(x, seed=2)
    rx = generalized_procrustes(x, random_state=3)
    ry = generalized_procrustes(y, random_state=3)
    assert rx.reference == ry.reference and rx.n_iter == ry.n_iter
    qr = q[rx.reference]
    scale = np.abs(rx.aligned).max()
    assert np.abs(ry.aligned - rx.aligned @ qr).max() < 1e-8 * scale
    for i in range(8):
        assert np.abs(ry.rotations[i] - q[i].T @ rx.rotations[i] @ qr).max() < 1e-8
    back = np.einsum("nvi,nij->nvj", y, ry.rotations) + ry.translations[:, None]
    assert np.abs(back - ry.aligned).max() < 1e-8 * scale


def test_convergence_on_the_procrustes_distance_between_means():
    """The loop stops at the first iteration whose mean is within tol (1e-5) of the previous one
    (Procrustes distance, dimensionless), the distances shrink, the mean is the mean of the
    aligned shapes, and a tighter tol takes more iterations."""
    x = tube_cohort(10, seed=4)[..., :3]
    res = generalized_procrustes(x, tol=1e-5)
    assert res.converged and res.distances[-1] < 1e-5
    assert all(d >= 1e-5 for d in res.distances[:-1])
    assert res.distances[-1] < res.distances[0]
    assert np.abs(res.mean - res.aligned.mean(axis=0)).max() < 1e-10
    tight = generalized_procrustes(x, tol=1e-12)
    assert tight.n_iter >= res.n_iter
    short = generalized_procrustes(x, tol=1e-30, max_iter=2)
    assert short.n_iter == 2 and not short.converged


def test_only_proper_rotations():
    """A mirror image is not aligned by a reflection: orthogonal_procrustes alone returns
    det = -1 here, proper_rotation det = +1, and it is the best rotation (no random rotation
    does better); every GPA rotation is orthonormal with det +1."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((50, 3)) * [5, 3, 1]
    a -= a.mean(0)
    b = a @ np.diag([1.0, 1.0, -1.0])
    r0, _ = orthogonal_procrustes(a, b)
    assert np.linalg.det(r0) < 0
    r = proper_rotation(a, b)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    best = np.linalg.norm(a @ r - b)
    others = Rotation.random(2000, random_state=1).as_matrix()
    assert np.all(np.linalg.norm(a @ others - b, axis=(1, 2)) >= best - 1e-9)
    x = tube_cohort(6)[..., :3]
    x[3] = x[3] @ np.diag([1.0, -1.0, 1.0])  # a mirrored sample in the cohort
    res = generalized_procrustes(x)
    assert np.allclose(np.linalg.det(res.rotations), 1.0, atol=1e-12)
    eye = np.einsum("nij,nkj->nik", res.rotations, res.rotations)
    assert np.abs(eye - np.eye(3)).max() < 1e-12


def test_seeded_and_deterministic():
    """The reference comes from random_state: the same seed gives bit-identical results, and
    every seed converges to the same aligned shapes up to one global rotation (GPA's frame)."""
    x = tube_cohort(7, seed=5)[..., :3]
    a = generalized_procrustes(x, random_state=11)
    b = generalized_procrustes(x, random_state=11)
    assert np.array_equal(a.aligned, b.aligned) and a.reference == b.reference
    refs = {generalized_procrustes(x, random_state=s).reference for s in range(10)}
    assert len(refs) > 1
    other = next(
        s for s in range(10) if generalized_procrustes(x, random_state=s).reference != a.reference
    )
    c = generalized_procrustes(x, random_state=other)
    d = procrustes_distance(a.mean, c.mean)
    assert d < 1e-4


def test_gsdf_rides_along_unrotated():
    """align_dense rotates only x, y, z: the GSDF column is unchanged bit for bit and the
    coordinates equal the GPA result; apply_alignment with the result's motions reproduces it."""
    x = tube_cohort(5)
    _, _, y = rigid(x[..., :3], seed=6)
    dense = np.concatenate([y, x[..., 3:]], axis=2)
    out, res = align_dense(dense)
    assert np.array_equal(out[..., 3], dense[..., 3])
    assert np.array_equal(out[..., :3], res.aligned)
    again = apply_alignment(dense, res.rotations, res.translations)
    assert np.abs(again - out).max() < 1e-9
    assert np.array_equal(again[..., 3], dense[..., 3])


def test_align_dataset_records_the_motions():
    """align_dataset returns the remeshed dataset aligned, with rotation(sample, row, column),
    translation(sample, xyz) such that aligned = original @ rotation + translation, and the
    GPA provenance in attrs."""
    x = tube_cohort(4, n_xi=20, n_eta=12)
    _, _, y = rigid(x[..., :3], seed=7)
    dense = np.concatenate([y, x[..., 3:]], axis=2)
    ds = remeshed_dataset({f"s{i}": dense[i] for i in range(4)}, 20, 12)
    out = align_dataset(ds)
    sh = out["shape"].values
    back = (
        np.einsum("nvi,nij->nvj", dense[..., :3], out["rotation"].values)
        + out["translation"].values[:, None]
    )
    assert np.abs(back - sh[..., :3]).max() < 1e-9
    assert np.array_equal(sh[..., 3], dense[..., 3])
    assert out.attrs["gpa_reference"] in {"s0", "s1", "s2", "s3"}
    assert out.attrs["gpa_converged"] == 1 and out.attrs["gpa_n_iter"] >= 1
    assert np.array_equal(ds["shape"].values, dense)  # the input is not modified


def test_motions_alone_from_a_strided_view_match_the_full_result():
    """GPA without the aligned copy (``return_aligned=False``), on the x, y, z *view* of an
    (n, v, 4) cohort that also holds the GSDF, finds the same rotations, translations and mean
    as on a contiguous copy (to 1e-12), and applying them gives the aligned shapes; stage 08's
    dataset is those shapes, its GSDF untouched."""
    x = rigid(tube_cohort(7, seed=4)[..., :3], seed=5)[2]
    dense = np.concatenate([x, tube_cohort(7, seed=4)[..., 3:]], axis=-1)
    view = dense[..., :3]
    assert not view.flags["C_CONTIGUOUS"]
    full = generalized_procrustes(np.ascontiguousarray(view), random_state=2)
    lean = generalized_procrustes(view, random_state=2, return_aligned=False)
    assert lean.aligned is None
    assert np.abs(lean.rotations - full.rotations).max() < 1e-12
    assert np.abs(lean.translations - full.translations).max() < 1e-9  # mm, |t| ~ 100 mm
    assert np.abs(lean.mean - full.mean).max() < 1e-9
    applied = apply_alignment(dense, lean.rotations, lean.translations)
    assert np.abs(applied[..., :3] - full.aligned).max() < 1e-9
    ds = remeshed_dataset({f"s{i}": d for i, d in enumerate(dense)}, 20, 12)
    out = align_dataset(ds, random_state=2)
    shape = out["shape"].transpose("sample", "vertex", "feature").values
    assert np.abs(shape[..., :3] - full.aligned).max() < 1e-9
    np.testing.assert_array_equal(shape[..., 3], dense[..., 3])


def test_align_dataset_reads_a_cohort_file_one_sample_at_a_time(tmp_path):
    """Stage 08 on the remeshed cohort opened lazily from its netCDF file (as the stage reads
    it) gives the same motions as on the same cohort in memory (to 1e-12), the same aligned
    shapes once both are stored (to the store's rounding, 2**-23 of a value), and
    the numpy memory it uses while aligning and writing the result does not grow with the
    cohort: from 20 to 80 samples (1.9 to 7.7 MB) its peak grows by less than a tenth of that
    (a few kB per sample of dask's task graph), where holding the input or the output would
    add all of it."""
    import tracemalloc

    import dask
    import xarray as xr

    from ssm_lib.pipeline.parts import netcdf_encoding

    peaks, sizes = [], []
    for n in (20, 80):
        x = tube_cohort(n, seed=9, n_xi=60, n_eta=50)
        x[..., :3] = rigid(x[..., :3], seed=3)[2]
        ds = remeshed_dataset({f"s{i}": d for i, d in enumerate(x)}, 60, 50)
        path, written = tmp_path / f"remesh{n}.nc", tmp_path / f"align{n}.nc"
        ds.to_netcdf(path, engine="netcdf4", encoding=netcdf_encoding(ds))
        stored = xr.load_dataset(path, engine="netcdf4")  # the cohort as the store rounds it
        in_memory = align_dataset(stored, random_state=1)
        with xr.open_dataset(path, engine="netcdf4") as lazy:
            tracemalloc.start()
            out = align_dataset(lazy, random_state=1)
            with dask.config.set(scheduler="synchronous"):
                out.to_netcdf(written, engine="netcdf4", encoding=netcdf_encoding(out))
            peaks.append(tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
        sizes.append(x.nbytes)
        np.testing.assert_allclose(out["rotation"].values, in_memory["rotation"].values, atol=1e-12)
        with xr.open_dataset(written, engine="netcdf4") as back:
            got = back["shape"].values
            assert back["shape"].encoding["chunksizes"] == (1, 3000, 4)
        want = in_memory["shape"].values
        assert np.all(np.abs(got - want) <= 2.0**-23 * np.abs(want) + 1e-12)
        # the GSDF rides along unchanged (rounding what is already rounded changes nothing)
        np.testing.assert_array_equal(got[..., 3], stored["shape"].values[..., 3])
    assert peaks[1] - peaks[0] < 0.1 * (sizes[1] - sizes[0]), (peaks, sizes)


def test_gpa_of_a_sequence_read_one_at_a_time_is_the_arrays():
    """generalized_procrustes on a sequence of per-sample arrays (what a cohort on disk gives)
    finds exactly the motions it finds on the stacked array; a sequence cannot return the
    aligned copy."""
    x = rigid(tube_cohort(6, seed=2)[..., :3], seed=8)[2]
    a = generalized_procrustes(x, random_state=4, return_aligned=False)
    b = generalized_procrustes([s for s in x], random_state=4, return_aligned=False)
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.translations, b.translations)
    with pytest.raises(ValueError, match="return_aligned=False"):
        generalized_procrustes(list(x))


def test_the_chunk_cache_is_limited_for_files_opened_after():
    """limit_chunk_cache sets netCDF's per-variable HDF5 chunk cache (64 MB by default) for the
    files the process opens from then on, keeping its other two settings."""
    import netCDF4

    from ssm_lib.io.chunk_cache import CHUNK_CACHE_BYTES, limit_chunk_cache

    before = netCDF4.get_chunk_cache()
    try:
        limit_chunk_cache()
        assert netCDF4.get_chunk_cache() == (CHUNK_CACHE_BYTES, *before[1:])
    finally:
        netCDF4.set_chunk_cache(*before)
