"""Refinement (beyond the paper): least squares on the facets of a joined cross-section.

Started from the paper's estimate (the join's order, lengths d(h) and normals), the lengths L_k
and normal angles alpha_k are adjusted to minimise Σ w_n (V_model − V_data)² over the measured
samples, with scipy.optimize.least_squares (trust-region reflective). The normals stay inside
their half-vector bins, [h − s/4, h + s/4] (a facet that left its bin would change which samples
it feeds, a jump the local model cannot see). Weights w_n = 1/σ_n² from the noise model
σ_n² = floor² + (rel·V)². The vertices are v_0 = (0, 0), v_{k+1} = v_k + L_k (sin α_k, −cos α_k).

Uncertainty: the covariance of the parameters is s²(JᵀJ)⁻¹ at the solution (s² the reduced
chi-square, or 1 when the weights are absolute), propagated linearly to the vertices.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from estimation.forward import visible_measure
from estimation.profile import Profile


@dataclass
class RefineResult:
    profile: Profile
    lengths: np.ndarray
    alphas: np.ndarray
    V_model: np.ndarray
    rms: float
    vertex_std: np.ndarray | None
    success: bool
    nfev: int


def _vertices(L, alpha_deg):
    a = np.radians(alpha_deg)
    w = np.stack([L * np.sin(a), -L * np.cos(a)], axis=1)
    return np.vstack([[0.0, 0.0], np.cumsum(w, axis=0)])


def _vertex_jacobian(L, alpha_deg):
    """d(vertices)/d(L, alpha) as an ((n+1)·2, 2n) matrix (alpha in degrees)."""
    n = L.size
    a = np.radians(alpha_deg)
    J = np.zeros((n + 1, 2, 2 * n))
    for k in range(n):
        dL = np.array([np.sin(a[k]), -np.cos(a[k])])
        da = L[k] * np.array([np.cos(a[k]), np.sin(a[k])]) * np.pi / 180.0
        J[k + 1 :, :, k] = dL
        J[k + 1 :, :, n + k] = da
    return J.reshape((n + 1) * 2, 2 * n)


def refine_profile(
    V, step_deg, faces, noise, uncertainty=True, max_nfev=60, deadline: float | None = None
) -> RefineResult:
    """Refine the facets ``faces`` (in join order; objects with ``length``, ``alpha_deg`` and
    ``h_deg``) against the grid ``V`` (NaN = not measured)."""
    g = V.shape[0]
    ii, jj = np.indices(V.shape)
    # only the samples of the faces' half-vector bins can change: a facet stays in its bin
    bins = np.array([int(round(2 * f.h_deg / step_deg)) for f in faces])
    in_bins = np.isin(ii + jj + 2, bins)
    mask = np.isfinite(V) & in_bins
    data = V[mask]
    del g
    floor, rel = noise
    top = float(np.nanmax(V))
    sigma = np.sqrt(floor**2 + (rel * np.abs(data)) ** 2 + (1e-6 * top) ** 2)
    n = len(faces)
    L0 = np.array([f.length for f in faces], float)
    a0 = np.array([f.alpha_deg for f in faces], float)
    h = np.array([f.h_deg for f in faces], float)
    half = step_deg / 4.0
    eps = 1e-7 * step_deg
    lo = np.concatenate([np.full(n, 1e-9 * L0.sum()), h - half + eps])
    hi = np.concatenate([np.full(n, np.inf), h + half - eps])
    x0 = np.clip(np.concatenate([L0, a0]), lo, hi)

    def model(p):
        v = _vertices(p[:n], p[n:])
        return visible_measure(Profile(v[:, 0], v[:, 1]), step_deg)

    best = {"cost": np.inf, "p": x0}

    def residual(p):
        if deadline is not None and time.perf_counter() > deadline:
            raise _OutOfTime(p)
        r = (model(p)[mask] - data) / sigma
        cost = float(r @ r)
        if cost < best["cost"]:
            best["cost"], best["p"] = cost, p.copy()
        return r

    diff = np.concatenate([np.full(n, 1e-6 * L0.mean()), np.full(n, 1e-4 * step_deg)])
    exact = floor == 0 and rel == 0
    # exact data must be matched to 1e-6 of max V: the default tolerances (1e-8 on the cost)
    # stop short of that; give it tight ones and more evaluations (the deadline still bounds it)
    tols = {"ftol": 1e-15, "xtol": 1e-15, "gtol": 1e-15} if exact else {}
    try:
        fit = least_squares(
            residual,
            x0,
            bounds=(lo, hi),
            x_scale="jac",
            diff_step=diff / np.maximum(np.abs(x0), 1e-12),
            max_nfev=max_nfev * 3 if exact else max_nfev,
            method="trf",
            **tols,
        )
        p, jac, fun, ok, nfev = fit.x, fit.jac, fit.fun, bool(fit.success), int(fit.nfev)
    except _OutOfTime:
        # out of time: keep the best point evaluated so far, not the start
        p, jac, fun, ok, nfev = best["p"], None, None, False, 0
        uncertainty = False
    v = _vertices(p[:n], p[n:])
    prof = Profile(v[:, 0], v[:, 1])
    Vm = visible_measure(prof, step_deg)
    full = np.isfinite(V)
    r = Vm[full] - V[full]  # over every measured sample, like the caller's residual
    vstd = None
    if uncertainty and jac is not None:
        J = jac
        dof = max(data.size - 2 * n, 1)
        chi2 = float(np.sum(fun**2)) / dof
        try:
            cov = np.linalg.pinv(J.T @ J) * (chi2 if floor == 0 and rel == 0 else max(chi2, 1.0))
            Jv = _vertex_jacobian(p[:n], p[n:])
            cv = Jv @ cov @ Jv.T
            vstd = np.sqrt(np.clip(np.diag(cv), 0, None)).reshape(n + 1, 2)
        except np.linalg.LinAlgError:
            vstd = None
    return RefineResult(prof, p[:n], p[n:], Vm, float(np.sqrt(np.mean(r**2))), vstd, ok, nfev)


class _OutOfTime(Exception):
    pass
