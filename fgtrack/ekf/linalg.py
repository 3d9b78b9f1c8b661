"""Small dense linear algebra for the filter's matrices, compiled, skipping known zeros.

The transition matrix and the measurement rows are mostly zeros in fixed
places (a magnetometer row touches 22 of the state's 61 entries); finding
each row's non-zero columns costs less than one multiplication by them, and
the inner loops then run over contiguous rows of P, which the compiler
vectorises. (At these sizes a BLAS call costs more in overhead than it saves.)
"""

from __future__ import annotations

import math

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
    """``out[:n_rows] = M[:n_rows] @ B`` with M's row pattern (:func:`row_pattern`).

    Four of M's entries at a time: each pass over a row of ``out`` does four
    multiply-adds per load and store.
    """
    n = B.shape[1]
    for i in range(n_rows):
        o = out[i]
        o[:] = 0.0
        c, cnt = 0, counts[i]
        while c + 4 <= cnt:
            j0, j1, j2, j3 = cols[i, c], cols[i, c + 1], cols[i, c + 2], cols[i, c + 3]
            a0, a1, a2, a3 = M[i, j0], M[i, j1], M[i, j2], M[i, j3]
            b0, b1, b2, b3 = B[j0], B[j1], B[j2], B[j3]
            for q in range(n):
                o[q] += a0 * b0[q] + a1 * b1[q] + a2 * b2[q] + a3 * b3[q]
            c += 4
        while c < cnt:
            j = cols[i, c]
            a = M[i, j]
            b = B[j]
            for q in range(n):
                o[q] += a * b[q]
            c += 1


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
    """``P -= Y[:m]^T Y[:m]`` (symmetric: the lower triangle computed, then mirrored).

    Four rows of Y at a time: each pass over a row of P does four
    multiply-adds per load and store.
    """
    n = P.shape[0]
    q = 0
    while q + 4 <= m:
        y0, y1, y2, y3 = Y[q], Y[q + 1], Y[q + 2], Y[q + 3]
        for i in range(n):
            a0, a1, a2, a3 = y0[i], y1[i], y2[i], y3[i]
            p = P[i]
            for j in range(i + 1):
                p[j] -= a0 * y0[j] + a1 * y1[j] + a2 * y2[j] + a3 * y3[j]
        q += 4
    while q < m:
        yq = Y[q]
        for i in range(n):
            a = yq[i]
            p = P[i]
            for j in range(i + 1):
                p[j] -= a * yq[j]
        q += 1
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
