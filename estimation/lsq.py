"""Bounded nonlinear least squares with order-fixed linear algebra (estimation.linalg).

min ½‖r(x)‖² subject to lo ≤ x ≤ hi, by Levenberg–Marquardt (Moré 1978, with Nielsen's damping
update) with a projected step: the Jacobian by forward differences of fixed absolute steps, the
damped normal equations (JᵀJ + μ D²) δ = −Jᵀr solved by Cholesky, D² = the largest diag(JᵀJ) seen
(Marquardt's scaling, ``x_scale='jac'`` in scipy's terms). A variable at a bound whose gradient
pushes it outward is held for that step; the step is clipped to the box. Its every sum is
index-ordered, so the path — and the point where it stops — is the same on every machine; it
replaces ``scipy.optimize.least_squares``, whose SVD and products run on the CPU's own BLAS
kernels (docs/estimator.md §10).

Stops (as scipy's): the cost falls by less than ``ftol`` of itself on an accepted step, the step
is below ``xtol`` of the scaled point, the scaled gradient's largest entry is below ``gtol`` of
‖r‖, or ``max_nfev`` evaluations of r are used (the Jacobian's not counted, as in scipy).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimation import linalg


@dataclass
class LsqResult:
    x: np.ndarray
    cost: float  # ½‖r‖²
    fun: np.ndarray
    jac: np.ndarray | None  # at x (None if never formed there)
    nfev: int
    success: bool
    status: str


def _jacobian(fun, x, r, h, lo, hi):
    """Forward differences with absolute steps ``h``, stepping backward where x + h leaves the
    box."""
    J = np.empty((r.size, x.size))
    for k in range(x.size):
        step = h[k] if x[k] + h[k] <= hi[k] else -h[k]
        xk = x.copy()
        xk[k] = x[k] + step
        J[:, k] = (fun(xk) - r) / (xk[k] - x[k])
    return J


def _box_step(JTJ, g, D2, mu, x, lo, hi, free):
    """The damped Gauss–Newton step on the box: solve for the free variables; a variable the
    step would carry past a bound is put on that bound and held, and the rest solved again
    with that move (at most once per variable). None when the system is not positive
    definite."""
    n = x.size
    dx = np.zeros(n)
    free = free.copy()
    for _ in range(n):
        idx = np.flatnonzero(free)
        if idx.size == 0:
            return dx
        held = np.flatnonzero(~free)
        rhs = -g[idx]
        if held.size:
            rhs = rhs - linalg.matmul(JTJ[np.ix_(idx, held)], dx[held])
        S = JTJ[np.ix_(idx, idx)] + mu * np.diag(D2[idx])
        d = linalg.solve_spd(S, rhs)
        if d is None:
            return None
        t = x[idx] + d
        out = (t < lo[idx]) | (t > hi[idx])
        dx[idx] = d
        if not out.any():
            return dx
        k = idx[out]
        dx[k] = np.clip(t[out], lo[k], hi[k]) - x[k]
        free[k] = False
    return dx


def least_squares_box(
    fun: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    step: np.ndarray,
    max_nfev: int,
    ftol: float = 1e-8,
    xtol: float = 1e-8,
    gtol: float = 1e-8,
) -> LsqResult:
    """Minimise ½‖fun(x)‖² on the box [lo, hi] from ``x0`` (clipped into it); ``step``: the
    absolute finite-difference step of each variable. ``fun`` may raise to stop the fit (the
    caller keeps its own best point)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    h = np.asarray(step, float)
    x = np.clip(np.asarray(x0, float), lo, hi)
    r = np.asarray(fun(x), float)
    nfev = 1
    cost = 0.5 * linalg.dot(r, r)
    J = _jacobian(fun, x, r, h, lo, hi)
    JTJ = linalg.gram(J)
    g = linalg.matmul(J.T, r)
    D2 = np.maximum(np.diag(JTJ).copy(), 1e-300)
    mu = 1.0  # relative to D²: the damping is μ·diag(JᵀJ), Marquardt's
    nu = 2.0
    status = "max_nfev"
    jac_at_x = True
    while nfev < max_nfev:
        held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        free = ~held
        gs = np.abs(g[free]) / np.sqrt(D2[free])
        scale = max(np.sqrt(2.0 * cost), 1e-300)
        if not free.any() or float(np.max(gs, initial=0.0)) <= gtol * scale:
            status = "gtol"
            break
        dx = _box_step(JTJ, g, D2, mu, x, lo, hi, free)
        if dx is None:
            mu *= nu
            nu *= 2.0
            if not mu < 1e300:
                status = "singular"
                break
            continue
        xn = np.clip(x + dx, lo, hi)
        dx = xn - x
        xs = np.sqrt(D2)
        if linalg.norm(dx * xs) <= xtol * (xtol + linalg.norm(x * xs)):
            status = "xtol"
            break
        rn = np.asarray(fun(xn), float)
        nfev += 1
        cn = 0.5 * linalg.dot(rn, rn)
        Jdx = linalg.matmul(J, dx)
        pred = -(linalg.dot(g, dx) + 0.5 * linalg.dot(Jdx, Jdx))
        rho = (cost - cn) / pred if pred > 0 else -1.0
        if cn < cost and rho > 0:
            small = cost - cn <= ftol * cost
            x, r, cost = xn, rn, cn
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if small:
                status = "ftol"
                jac_at_x = False
                break
            if nfev >= max_nfev:
                jac_at_x = False
                break
            J = _jacobian(fun, x, r, h, lo, hi)
            JTJ = linalg.gram(J)
            g = linalg.matmul(J.T, r)
            D2 = np.maximum(np.diag(JTJ).copy(), 1e-300)
        else:
            mu *= nu
            nu *= 2.0
    if not jac_at_x:
        J = _jacobian(fun, x, r, h, lo, hi)  # for the caller's covariance
    return LsqResult(x, cost, r, J, nfev, status != "max_nfev", status)
