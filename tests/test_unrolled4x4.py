import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from ragnar_jax.unrolled4x4 import (as_entries, cholesky_entries, cholesky_solve4, from_entries, inv4, solve4,
                                sqrtm_spd_entries)

finite = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=50, deadline=None, derandomize=True)  # the same examples every run
@given(arrays(np.float64, (4, 4), elements=finite), arrays(np.float64, (4,), elements=finite))
def test_solve4_matches_numpy(a, b):
    # strictly diagonally dominant (|a_ii| >= 40 > 30 >= the rest of its row), so cond_inf(a) <=
    # 90 / 10 (Varah) on every draw; 20 I was not enough (20 I - 5 ones(4, 4) is singular)
    a = a + 50 * np.eye(4)
    x, det = solve4(a, b)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(det, np.linalg.det(a), rtol=1e-9)
    inv, _ = inv4(a)
    np.testing.assert_allclose(inv @ a, np.eye(4), atol=1e-12)


def test_cholesky_solve4_batched():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(100, 4, 4))
    m = q @ np.swapaxes(q, 1, 2) + 1e-3 * np.eye(4)
    b = rng.normal(size=(100, 4))
    x, pivot = cholesky_solve4(m, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, x), b, atol=1e-8)
    assert np.all(pivot > 0)
    _, pivot = cholesky_solve4(-np.eye(4), np.ones(4))
    assert pivot < 0


def test_cholesky_entries_factor_the_matrix():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4, 4))
    m = q @ np.swapaxes(q, 1, 2) + 1e-2 * np.eye(4)
    low, inv_d, pivots = cholesky_entries({(i, j): m[:, i, j] for i in range(4) for j in range(i, 4)})
    ell = np.zeros_like(m)
    for j in range(4):
        ell[:, j, j] = 1.0 / np.asarray(inv_d[j])
        for i in range(j + 1, 4):
            ell[:, i, j] = low[(i, j)]
    np.testing.assert_allclose(ell @ np.swapaxes(ell, 1, 2), m, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.prod(np.stack(pivots), axis=0), np.linalg.det(m), rtol=1e-10)


@pytest.mark.parametrize("log_cond", [0.5, 2, 4, 5])
def test_sqrtm_spd_matches_the_eigendecomposition(log_cond):
    rng = np.random.default_rng(int(10 * log_cond))
    n = 200
    q, _ = np.linalg.qr(rng.normal(size=(n, 4, 4)))
    lam = 10 ** rng.uniform(-log_cond / 2, log_cond / 2, size=(n, 4))
    lam[:, 0], lam[:, 1] = 10 ** (-log_cond / 2), 10 ** (log_cond / 2)  # the full condition
    lam *= 10 ** rng.uniform(-3, 3, size=(n, 1))  # and any scale
    a = q @ (lam[:, :, None] * np.swapaxes(q, 1, 2))
    a_inv = q @ ((1 / lam)[:, :, None] * np.swapaxes(q, 1, 2))
    want = q @ (np.sqrt(lam)[:, :, None] * np.swapaxes(q, 1, 2))
    got = np.asarray(from_entries(sqrtm_spd_entries(as_entries(a), as_entries(a_inv), np.prod(lam, axis=1))))
    err = np.linalg.norm(got - want, axis=(1, 2)) / np.linalg.norm(want, axis=(1, 2))
    assert err.max() < 1e-11
    np.testing.assert_array_equal(got, np.swapaxes(got, 1, 2))  # symmetric by construction
