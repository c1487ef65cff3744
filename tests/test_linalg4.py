import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from ragnar_jax.linalg4 import cholesky_solve4, inv4, solve4

finite = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (4, 4), elements=finite), arrays(np.float64, (4,), elements=finite))
def test_solve4_matches_numpy(a, b):
    a = a + 20 * np.eye(4)  # keep it well conditioned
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
