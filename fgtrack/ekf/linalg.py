"""Small dense linear algebra for the filter's matrices, compiled, skipping known zeros.

The transition matrix and the measurement rows are mostly zeros in fixed
places (a magnetometer row touches 22 of the state's 61 entries); finding
each row's non-zero columns costs less than one multiplication by them, and
the inner loops then run over contiguous rows of P, which the compiler
vectorises. (At these sizes a BLAS call costs more in overhead than it saves.)
"""

from __future__ import annotations

import math

import numpy as np

from fgtrack.models.jit import njit, njit_reassoc


@njit
def row_pattern(M, n_rows, cols, counts):
    """The non-zero columns of each of M's first ``n_rows`` rows: ``cols[i, :counts[i]]``."""
    for i in range(n_rows):
        c = 0
        for j in range(M.shape[1]):
            if M[i, j] != 0.0:
                cols[i, c] = j
                c += 1
        counts[i] = c


@njit_reassoc
def sparse_times(M, n_rows, cols, counts, B, out):
    """``out[:n_rows] = M[:n_rows] @ B`` with M's row pattern (:func:`row_pattern`)."""
    n = B.shape[1]
    for i in range(n_rows):
        o = out[i]
        o[:] = 0.0
        for c in range(counts[i]):
            j = cols[i, c]
            a = M[i, j]
            b = B[j]
            for q in range(n):
                o[q] += a * b[q]


@njit_reassoc
def times_sparse_t(B, n_rows_b, M, n_rows, cols, counts, out):
    """``out[:n_rows_b, :n_rows] = B[:n_rows_b] @ M[:n_rows].T`` with M's row pattern."""
    for i in range(n_rows_b):
        for j in range(n_rows):
            acc = 0.0
            for c in range(counts[j]):
                q = cols[j, c]
                acc += B[i, q] * M[j, q]
            out[i, j] = acc


@njit
def cholesky(S, m, C):
    """Lower Cholesky factor of ``S[:m, :m]`` into ``C``; False if S is not numerically positive definite."""
    for j in range(m):
        d = S[j, j]
        for q in range(j):
            d -= C[j, q] * C[j, q]
        if not d > 0.0:
            return False
        C[j, j] = math.sqrt(d)
        for i in range(j + 1, m):
            e = S[i, j]
            for q in range(j):
                e -= C[i, q] * C[j, q]
            C[i, j] = e / C[j, j]
        for i in range(j):
            C[i, j] = 0.0
    return True


@njit_reassoc
def forward_substitute(C, m, B, r, Y, z):
    """``Y = C^-1 B[:m]`` and ``z = C^-1 r[:m]`` for the lower triangular ``C[:m, :m]``."""
    n = B.shape[1]
    for i in range(m):
        y = Y[i]
        y[:] = B[i]
        e = r[i]
        for q in range(i):
            c = C[i, q]
            if c == 0.0:
                continue
            yq = Y[q]
            for j in range(n):
                y[j] -= c * yq[j]
            e -= c * z[q]
        inv = 1.0 / C[i, i]
        for j in range(n):
            y[j] *= inv
        z[i] = e * inv


@njit_reassoc
def subtract_gram(P, Y, m):
    """``P -= Y[:m]^T Y[:m]`` (symmetric: the lower triangle computed, then mirrored)."""
    n = P.shape[0]
    for q in range(m):
        yq = Y[q]
        for i in range(n):
            a = yq[i]
            if a == 0.0:
                continue
            p = P[i]
            for j in range(i + 1):
                p[j] -= a * yq[j]
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
