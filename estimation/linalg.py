"""Order-fixed linear algebra: the same bits on every machine.

BLAS and LAPACK (OpenBLAS behind numpy and scipy) pick their kernels by CPU — SSE3, AVX2 with
FMA, AVX-512 — and each sums in its own order, so ``a @ b``, ``np.linalg.norm``, ``lstsq``,
``svd``, ``scipy.optimize.nnls`` and ``least_squares`` give results that differ in their last
bits from one machine to another (``OPENBLAS_CORETYPE=Prescott`` against ``Haswell`` on the same
CPU shows it). The estimator's decisions — which join, which face, when a fit stops — then
take other paths (docs/estimator.md §10). Everything here is a plain numba loop (no ``fastmath``,
so no reassociation and no fused multiply-add; no ``parallel``), summing in index order: the
result depends on the input's bits alone, not on the CPU, the thread count or the load.

The sizes are the estimator's: dot products of up to ~10⁵ values, matrices of up to a few
thousand rows by a few hundred columns. Sums are compensated (Neumaier) where a single sum
decides something (dot products, norms); the factorisations are the textbook ones (Householder
QR with column pivoting, Cholesky, cyclic Jacobi for symmetric eigenproblems and one-sided
Jacobi for the SVD), in a fixed sweep order.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = np.finfo(float).eps


@njit(cache=True, nogil=True)
def _dot(a, b):
    s = 0.0
    c = 0.0
    for i in range(a.size):
        x = a[i] * b[i]
        t = s + x
        if abs(s) >= abs(x):
            c += (s - t) + x
        else:
            c += (x - t) + s
        s = t
    return s + c


def dot(a, b) -> float:
    """Σ a_i b_i of two 1-D arrays, compensated, in index order."""
    a = np.ascontiguousarray(a, dtype=float).ravel()
    b = np.ascontiguousarray(b, dtype=float).ravel()
    if a.size != b.size:
        raise ValueError(f"dot of sizes {a.size} and {b.size}")
    return float(_dot(a, b))


def norm(a) -> float:
    """The Euclidean norm ‖a‖ (any shape, flattened), scaled so that it neither over- nor
    underflows."""
    a = np.ascontiguousarray(a, dtype=float).ravel()
    if a.size == 0:
        return 0.0
    m = float(np.max(np.abs(a)))
    if not (m > 0 and np.isfinite(m)):
        return m
    s = a / m
    return m * float(np.sqrt(_dot(s, s)))


@njit(cache=True, nogil=True)
def _matmul(A, B):
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            if a == 0.0:
                continue
            for j in range(m):
                out[i, j] += a * B[p, j]
    return out


def matmul(A, B) -> np.ndarray:
    """A @ B for 2-D (or 1-D, as a row or column) float arrays, each output element summed in
    index order."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    a1, b1 = A.ndim == 1, B.ndim == 1
    A2 = np.ascontiguousarray(A.reshape(1, -1) if a1 else A)
    B2 = np.ascontiguousarray(B.reshape(-1, 1) if b1 else B)
    if A2.shape[1] != B2.shape[0]:
        raise ValueError(f"matmul of shapes {A.shape} and {B.shape}")
    out = _matmul(A2, B2)
    if a1 and b1:
        return out[0, 0]
    if a1:
        return out[0]
    if b1:
        return out[:, 0]
    return out


@njit(cache=True, nogil=True)
def _gram(A):
    m, n = A.shape
    G = np.zeros((n, n))
    for r in range(m):
        for i in range(n):
            a = A[r, i]
            if a == 0.0:
                continue
            for j in range(i, n):
                G[i, j] += a * A[r, j]
    for i in range(n):
        for j in range(i):
            G[i, j] = G[j, i]
    return G


def gram(A) -> np.ndarray:
    """AᵀA (symmetric, exactly)."""
    return _gram(np.ascontiguousarray(A, dtype=float))


@njit(cache=True, nogil=True)
def _qr_solve(A, b, rcond):
    """Householder QR with column pivoting; the basic least-squares solution (columns beyond
    the numerical rank set to 0) and the rank."""
    m, n = A.shape
    R = A.copy()
    y = b.copy()
    perm = np.arange(n)
    cn = np.zeros(n)
    for j in range(n):
        s = 0.0
        for i in range(m):
            s += R[i, j] * R[i, j]
        cn[j] = s
    kmax = min(m, n)
    rank = 0
    r00 = 0.0
    for k in range(kmax):
        # pivot: the remaining column of largest norm (the first one on ties)
        p = k
        for j in range(k + 1, n):
            if cn[j] > cn[p]:
                p = j
        if p != k:
            for i in range(m):
                t = R[i, k]
                R[i, k] = R[i, p]
                R[i, p] = t
            t2 = cn[k]
            cn[k] = cn[p]
            cn[p] = t2
            t3 = perm[k]
            perm[k] = perm[p]
            perm[p] = t3
        s = 0.0
        for i in range(k, m):
            s += R[i, k] * R[i, k]
        nrm = np.sqrt(s)
        if k == 0:
            r00 = nrm
        if nrm <= rcond * r00 or nrm == 0.0:
            break
        alpha = -nrm if R[k, k] >= 0 else nrm
        v = R[k:, k].copy()
        v[0] -= alpha
        vv = 0.0
        for i in range(v.size):
            vv += v[i] * v[i]
        if vv > 0.0:
            for j in range(k, n):
                s = 0.0
                for i in range(v.size):
                    s += v[i] * R[k + i, j]
                f = 2.0 * s / vv
                for i in range(v.size):
                    R[k + i, j] -= f * v[i]
            s = 0.0
            for i in range(v.size):
                s += v[i] * y[k + i]
            f = 2.0 * s / vv
            for i in range(v.size):
                y[k + i] -= f * v[i]
        rank += 1
        for j in range(k + 1, n):
            cn[j] = 0.0
            for i in range(k + 1, m):
                cn[j] += R[i, j] * R[i, j]
    z = np.zeros(n)
    for k in range(rank - 1, -1, -1):
        s = y[k]
        for j in range(k + 1, rank):
            s -= R[k, j] * z[j]
        z[k] = s / R[k, k]
    x = np.zeros(n)
    for k in range(n):
        x[perm[k]] = z[k]
    return x, rank


def lstsq(A, b, rcond: float | None = None) -> tuple[np.ndarray, int]:
    """The least-squares solution of A x ≈ b (A: m × n, full rank: the unique one; rank
    deficient: the basic solution, the columns beyond the numerical rank at 0) and the rank.
    ``rcond``: columns whose remaining norm is below this share of the first are dropped
    (default: machine ε · max(m, n))."""
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float).ravel()
    if A.ndim != 2 or A.shape[0] != b.size:
        raise ValueError(f"lstsq of shapes {A.shape} and {b.shape}")
    rc = _EPS * max(A.shape) if rcond is None else float(rcond)
    x, rank = _qr_solve(A, b, rc)
    return x, int(rank)


@njit(cache=True, nogil=True)
def _cholesky_solve(S, g):
    """Solve S x = g for a symmetric positive definite S; (x, ok)."""
    n = S.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.zeros(n), False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    y = np.zeros(n)
    for i in range(n):
        t = g[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        t = y[i]
        for k in range(i + 1, n):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]
    return x, True


def solve_spd(S, g) -> np.ndarray | None:
    """x with S x = g for a symmetric positive definite S (Cholesky); None if it is not."""
    x, ok = _cholesky_solve(np.ascontiguousarray(S, float), np.ascontiguousarray(g, float))
    return x if ok else None


def inv_spd(S) -> np.ndarray:
    """The inverse of a symmetric positive definite matrix (Cholesky, column by column), or its
    pseudo-inverse (:func:`pinv_sym`) when it is not positive definite."""
    S = np.ascontiguousarray(S, float)
    n = S.shape[0]
    out = np.empty((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        x, ok = _cholesky_solve(S, e)
        if not ok:
            return pinv_sym(S)
        out[:, j] = x
    return 0.5 * (out + out.T)


def solve2(M, r) -> np.ndarray | None:
    """x with M x = r for a 2 × 2 M (Cramer's rule); None when |det M| < 1e-12."""
    a, b, c, d = float(M[0][0]), float(M[0][1]), float(M[1][0]), float(M[1][1])
    det = a * d - b * c
    if abs(det) < 1e-12:
        return None
    return np.array([(d * r[0] - b * r[1]) / det, (a * r[1] - c * r[0]) / det])


@njit(cache=True, nogil=True)
def _jacobi_eigh(S, sweeps):
    """Cyclic Jacobi: eigenvalues and eigenvectors (columns) of a symmetric S."""
    n = S.shape[0]
    A = S.copy()
    V = np.eye(n)
    for _ in range(sweeps):
        off = 0.0
        diag = 0.0
        for i in range(n):
            diag += A[i, i] * A[i, i]
            for j in range(i + 1, n):
                off += A[i, j] * A[i, j]
        if off <= 1e-30 * diag or off == 0.0:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp = A[k, p]
                    akq = A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):
                    apk = A[p, k]
                    aqk = A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(n):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    w = np.zeros(n)
    for i in range(n):
        w[i] = A[i, i]
    return w, V


def eigh(S) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and eigenvectors (columns) of a symmetric matrix."""
    S = np.ascontiguousarray(S, float)
    S = 0.5 * (S + S.T)
    w, V = _jacobi_eigh(S, 100)
    order = np.argsort(w, kind="stable")
    return w[order], V[:, order]


def pinv_sym(S, rcond: float = 1e-15) -> np.ndarray:
    """The pseudo-inverse of a symmetric positive semi-definite matrix (eigenvalues below
    ``rcond`` of the largest are dropped), as ``np.linalg.pinv`` does it by SVD."""
    w, V = eigh(S)
    top = float(np.max(np.abs(w))) if w.size else 0.0
    inv = np.where(np.abs(w) > rcond * top, 1.0 / np.where(w == 0, 1.0, w), 0.0)
    return matmul(V * inv[None, :], V.T)


@njit(cache=True, nogil=True)
def _svd_jacobi(M, sweeps):
    """One-sided Jacobi (Hestenes) on the columns of M (m × n, m >= n): U·diag(s) = M·V."""
    m, n = M.shape
    U = M.copy()
    V = np.eye(n)
    for _ in range(sweeps):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                a = 0.0
                b = 0.0
                g = 0.0
                for i in range(m):
                    a += U[i, p] * U[i, p]
                    b += U[i, q] * U[i, q]
                    g += U[i, p] * U[i, q]
                if g == 0.0 or abs(g) <= 1e-15 * np.sqrt(a * b):
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * g)
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = c * t
                for i in range(m):
                    up = U[i, p]
                    uq = U[i, q]
                    U[i, p] = c * up - s * uq
                    U[i, q] = s * up + c * uq
                for i in range(n):
                    vp = V[i, p]
                    vq = V[i, q]
                    V[i, p] = c * vp - s * vq
                    V[i, q] = s * vp + c * vq
        if not rotated:
            break
    s = np.zeros(n)
    for j in range(n):
        t = 0.0
        for i in range(m):
            t += U[i, j] * U[i, j]
        s[j] = np.sqrt(t)
    return s, V


def singular(M) -> tuple[np.ndarray, np.ndarray]:
    """Singular values (descending) and right singular vectors (rows, as ``np.linalg.svd``'s
    ``vt``) of M (m × n, m >= n), by one-sided Jacobi."""
    M = np.ascontiguousarray(M, float)
    if M.shape[0] < M.shape[1]:
        M = np.vstack([M, np.zeros((M.shape[1] - M.shape[0], M.shape[1]))])
    s, V = _svd_jacobi(M, 60)
    order = np.argsort(-s, kind="stable")
    return s[order], V[:, order].T


def nnls(A, b, maxiter: int | None = None) -> tuple[np.ndarray, float]:
    """min ‖A x − b‖ subject to x ≥ 0 (Lawson & Hanson's active set, as
    ``scipy.optimize.nnls``), with its sub-problems solved by :func:`lstsq`. Ties in the choice
    of the next variable go to the lowest index. Returns (x, ‖A x − b‖)."""
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float).ravel()
    m, n = A.shape
    maxiter = 3 * n if maxiter is None else int(maxiter)
    x = np.zeros(n)
    passive = np.zeros(n, bool)
    AT = np.ascontiguousarray(A.T)
    tol = 10.0 * _EPS * float(np.max(np.sum(np.abs(A), axis=0), initial=0.0)) * max(m, n)
    w = matmul(AT, b - matmul(A, x))
    it = 0
    while it < maxiter and not passive.all():
        cand = np.where(~passive, w, -np.inf)
        j = int(np.argmax(cand))
        if not cand[j] > tol:
            break
        passive[j] = True
        while True:
            it += 1
            idx = np.flatnonzero(passive)
            s = np.zeros(n)
            s[idx] = lstsq(A[:, idx], b)[0]
            if np.all(s[idx] > 0) or it >= maxiter:
                x = np.maximum(s, 0.0)
                break
            neg = idx[s[idx] <= 0]
            ratio = x[neg] / (x[neg] - s[neg])
            alpha = float(np.min(ratio))
            x = x + alpha * (s - x)
            passive &= ~(x <= tol)
            x[~passive] = 0.0
            if not passive.any():
                break
        w = matmul(AT, b - matmul(A, x))
    return x, norm(matmul(A, x) - b)
