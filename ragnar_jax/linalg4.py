"""Unrolled 4x4 linear algebra for batched small systems.

XLA runs a batched LAPACK call per matrix; written out element by element, the same algebra
fuses into a few vector loops over the batch. Inputs are (..., 4, 4) and (..., 4).
"""

from __future__ import annotations

import jax.numpy as jnp


def inv4(a):
    """Inverse and determinant of (..., 4, 4) matrices by cofactors: (inverse, det)."""
    e = [[a[..., i, j] for j in range(4)] for i in range(4)]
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
    inv = jnp.stack([jnp.stack(row, axis=-1) for row in adj], axis=-2) / det[..., None, None]
    return inv, det


def matvec4(a, x):
    """(..., 4, 4) @ (..., 4) as broadcast multiply and sum (fuses under vmap)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def solve4(a, b):
    """Solve a x = b for (..., 4, 4) a and (..., 4) b by cofactors: (x, det)."""
    inv, det = inv4(a)
    return matvec4(inv, b), det


def cholesky_solve4(m, b):
    """Solve m x = b for symmetric positive definite (..., 4, 4) m, unrolled Cholesky.

    Returns (x, min_pivot): the smallest squared pivot, <= 0 where m is not positive definite.
    """
    n = 4
    low = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    pivots = []
    for j in range(n):
        d = m[..., j, j]
        for k in range(j):
            d = d - low[j][k] * low[j][k]
        pivots.append(d)
        ljj = jnp.sqrt(jnp.where(d > 0, d, jnp.ones_like(d)))
        inv_diag[j] = 1.0 / ljj
        low[j][j] = ljj
        for i in range(j + 1, n):
            v = m[..., i, j]
            for k in range(j):
                v = v - low[i][k] * low[j][k]
            low[i][j] = v * inv_diag[j]
    y = [None] * n
    for i in range(n):
        v = b[..., i]
        for k in range(i):
            v = v - low[i][k] * y[k]
        y[i] = v * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        v = y[i]
        for k in range(i + 1, n):
            v = v - low[k][i] * x[k]
        x[i] = v * inv_diag[i]
    min_pivot = jnp.min(jnp.stack(pivots, axis=-1), axis=-1)
    return jnp.stack(x, axis=-1), min_pivot
