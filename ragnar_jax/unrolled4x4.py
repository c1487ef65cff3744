"""Unrolled 4x4 linear algebra for batched small systems.

XLA runs a batched LAPACK call per matrix; written out element by element, the same algebra
fuses into a few vector loops over the batch. The `*_entries` functions take matrices as
nested lists `a[i][j]` of equally shaped arrays (the structure-of-arrays layout of
`soa_model`); the others take (..., 4, 4) arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def inv4_entries(e, barrier: bool = True):
    """Inverse (nested lists) and determinant of a 4x4 matrix given as entries e[i][j].

    barrier=False lets XLA fuse the inverse with the expressions of its entries (see
    `cholesky_entries` for why it does not by default).
    """
    if barrier:
        e = jax.lax.optimization_barrier(e)
    s0 = e[0][0] * e[1][1] - e[1][0] * e[0][1]
    s1 = e[0][0] * e[1][2] - e[1][0] * e[0][2]
    s2 = e[0][0] * e[1][3] - e[1][0] * e[0][3]
    s3 = e[0][1] * e[1][2] - e[1][1] * e[0][2]
    s4 = e[0][1] * e[1][3] - e[1][1] * e[0][3]
    s5 = e[0][2] * e[1][3] - e[1][2] * e[0][3]
    c5 = e[2][2] * e[3][3] - e[3][2] * e[2][3]
    c4 = e[2][1] * e[3][3] - e[3][1] * e[2][3]
    c3 = e[2][1] * e[3][2] - e[3][1] * e[2][2]
    c2 = e[2][0] * e[3][3] - e[3][0] * e[2][3]
    c1 = e[2][0] * e[3][2] - e[3][0] * e[2][2]
    c0 = e[2][0] * e[3][1] - e[3][0] * e[2][1]
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    adj = [
        [e[1][1] * c5 - e[1][2] * c4 + e[1][3] * c3, -e[0][1] * c5 + e[0][2] * c4 - e[0][3] * c3,
         e[3][1] * s5 - e[3][2] * s4 + e[3][3] * s3, -e[2][1] * s5 + e[2][2] * s4 - e[2][3] * s3],
        [-e[1][0] * c5 + e[1][2] * c2 - e[1][3] * c1, e[0][0] * c5 - e[0][2] * c2 + e[0][3] * c1,
         -e[3][0] * s5 + e[3][2] * s2 - e[3][3] * s1, e[2][0] * s5 - e[2][2] * s2 + e[2][3] * s1],
        [e[1][0] * c4 - e[1][1] * c2 + e[1][3] * c0, -e[0][0] * c4 + e[0][1] * c2 - e[0][3] * c0,
         e[3][0] * s4 - e[3][1] * s2 + e[3][3] * s0, -e[2][0] * s4 + e[2][1] * s2 - e[2][3] * s0],
        [-e[1][0] * c3 + e[1][1] * c1 - e[1][2] * c0, e[0][0] * c3 - e[0][1] * c1 + e[0][2] * c0,
         -e[3][0] * s3 + e[3][1] * s1 - e[3][2] * s0, e[2][0] * s3 - e[2][1] * s1 + e[2][2] * s0],
    ]
    inv_det = 1.0 / det
    return [[a * inv_det for a in row] for row in adj], det


def solve4_entries(e, b):
    """Solve a x = b, a as entries e[i][j], b as 4 entries: (x (list of 4), det)."""
    inv, det = inv4_entries(e)
    return [inv[i][0] * b[0] + inv[i][1] * b[1] + inv[i][2] * b[2] + inv[i][3] * b[3]
            for i in range(4)], det


def cholesky_entries(m):
    """Lower Cholesky factor of a symmetric positive definite 4x4, unrolled.

    m: any mapping with m[(i, j)] for i <= j (the upper triangle). Returns (low, inv_diag,
    pivots): low[(i, j)] for i > j, the reciprocal diagonal inv_diag[j] = 1 / L_jj, and the
    squared pivots L_jj^2 (<= 0 where m is not positive definite; the diagonal then uses 1).
    """
    # Each input is used by several outputs; without the barrier XLA fuses (and so repeats)
    # the whole expression of every entry into each of its consumers.
    m = jax.lax.optimization_barrier(dict(m))
    n = 4
    low = {}
    inv_d = [None] * n
    pivots = []
    for j in range(n):
        dj = m[(j, j)]
        for k in range(j):
            dj = dj - low[(j, k)] * low[(j, k)]
        pivots.append(dj)
        inv_d[j] = 1.0 / jnp.sqrt(jnp.where(dj > 0, dj, 1.0))
        for i in range(j + 1, n):
            v = m[(j, i)]
            for k in range(j):
                v = v - low[(i, k)] * low[(j, k)]
            low[(i, j)] = v * inv_d[j]
    return low, inv_d, pivots


def cholesky_solve_entries(m, b):
    """Solve m x = b for symmetric positive definite m, unrolled Cholesky.

    m: any mapping with m[(i, j)] for i <= j (the upper triangle); b: 4 entries.
    Returns (x (list of 4), min pivot): the smallest squared pivot, <= 0 where m is not
    positive definite.
    """
    b = jax.lax.optimization_barrier(list(b))
    low, inv_d, pivots = cholesky_entries(m)
    n = 4
    y = []
    for i in range(n):
        v = b[i]
        for k in range(i):
            v = v - low[(i, k)] * y[k]
        y.append(v * inv_d[i])
    x = [None] * n
    for i in reversed(range(n)):
        v = y[i]
        for k in range(i + 1, n):
            v = v - low[(k, i)] * x[k]
        x[i] = v * inv_d[i]
    pivot = jnp.minimum(jnp.minimum(pivots[0], pivots[1]), jnp.minimum(pivots[2], pivots[3]))
    return x, pivot


def matmul4_entries(a, b):
    """a @ b for 4x4 matrices given as entries."""
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j]
             for j in range(4)] for i in range(4)]


def _eye(i, j):
    return 1.0 if i == j else 0.0


def sqrtm_spd_entries(a, a_inv, det, iterations: int = 8):
    """Principal square root of a symmetric positive definite 4x4 `a`, given as entries.

    Denman-Beavers iteration in product form with determinant scaling (Higham, Functions of
    Matrices, 2008, chapter 6), a fixed number of steps in a `lax.scan`: only 4x4 inverses and
    products written out element by element, so it fuses over the batch like the rest of
    `soa_model` (no LAPACK call), and its derivatives are smooth where eigenvalues
    coincide (those of an eigendecomposition are not). The caller passes `a`'s inverse and
    determinant, which makes the first step exact: the cofactor inverses then only see
    matrices of condition about sqrt(cond(a)) / 4. Relative error (measured on random
    matrices): about 1e-13 in float64 and 1e-4 in float32 up to cond(a) = 1e5.
    """
    mu = jnp.abs(det) ** -0.125
    mu2 = mu * mu
    y = [[0.5 * (mu * a[i][j] + _eye(i, j) / mu) for j in range(4)] for i in range(4)]
    m = [[0.5 * (_eye(i, j) + 0.5 * (mu2 * a[i][j] + a_inv[i][j] / mu2)) for j in range(4)]
         for i in range(4)]

    def step(ym, _):
        y, m = ym
        m_inv, det = inv4_entries(m, barrier=False)
        mu = jnp.abs(det) ** -0.125
        mu2 = mu * mu
        t = [[_eye(i, j) + m_inv[i][j] / mu2 for j in range(4)] for i in range(4)]
        y = [[0.5 * mu * v for v in row] for row in matmul4_entries(y, t)]
        m = [[0.5 * (_eye(i, j) + 0.5 * (mu2 * m[i][j] + m_inv[i][j] / mu2)) for j in range(4)]
             for i in range(4)]
        return (y, m), None

    # a loop, not unrolled: one traced step keeps compile time and the B = 1 cycle of `hil` short
    (y, _), _ = jax.lax.scan(step, (y, m), None, length=iterations - 1)
    return [[0.5 * (y[i][j] + y[j][i]) for j in range(4)] for i in range(4)]


def as_entries(a):
    """(..., 4, 4) array -> nested lists of its entries, e[i][j] (...,)."""
    return [[a[..., i, j] for j in range(4)] for i in range(4)]


def from_entries(e):
    """Nested lists of entries e[i][j] (...,) -> the (..., 4, 4) array."""
    return jnp.stack([jnp.stack(row, axis=-1) for row in e], axis=-2)


def inv4(a):
    """Inverse and determinant of (..., 4, 4) matrices by cofactors: (inverse, det)."""
    inv, det = inv4_entries(as_entries(a))
    return from_entries(inv), det


def matvec4(a, x):
    """(..., 4, 4) @ (..., 4) as broadcast multiply and sum (fuses under vmap)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def solve4(a, b):
    """Solve a x = b for (..., 4, 4) a and (..., 4) b by cofactors: (x, det)."""
    x, det = solve4_entries(as_entries(a), [b[..., i] for i in range(4)])
    return jnp.stack(x, axis=-1), det


def cholesky_solve4(m, b):
    """Solve m x = b for symmetric positive definite (..., 4, 4) m: (x, min pivot)."""
    upper = {(i, j): m[..., i, j] for i in range(4) for j in range(i, 4)}
    x, pivot = cholesky_solve_entries(upper, [b[..., i] for i in range(4)])
    return jnp.stack(x, axis=-1), pivot
