"""Refinement (beyond the paper): least squares on the facets of a joined cross-section.

Started from the paper's estimate (the join's order, lengths d(h) and normals), the lengths L_k
and normal angles alpha_k are adjusted to minimise Σ w_n (V_model − V_data)² over the measured
samples, with estimation.lsq (bounded Levenberg–Marquardt on order-fixed linear algebra, so the
same on every machine; it replaced scipy's least_squares, whose kernels the CPU picks). The
normals stay inside
their half-vector bins, [h − s/4, h + s/4] (a facet that left its bin would change which samples
it feeds, a jump the local model cannot see). Weights w_n = 1/σ_n² from the noise model
σ_n² = floor² + (rel·V)². The vertices are v_0 = (0, 0), v_{k+1} = v_k + L_k (sin α_k, −cos α_k).

Filler facets (estimation.estimator: facets the light never reaches, which no main face shows)
may sit between the faces; each is refined as a free vector (dx, dz) with dx > 0.

Uncertainty: the covariance of the parameters is s²(JᵀJ)⁻¹ at the solution (s² the reduced
chi-square, or 1 when the weights are absolute), propagated linearly to the vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation import budget as work
from estimation import linalg
from estimation._kernels import grid_visible, masked_rss
from estimation.forward import grid_directions, visible_measure
from estimation.lsq import least_squares_box
from estimation.profile import Profile


@dataclass
class RefineResult:
    profile: Profile
    lengths: np.ndarray  # per item of ``faces`` (a filler's: its vector's length)
    alphas: np.ndarray  # degrees, per item (a filler's: its vector's direction)
    V_model: np.ndarray
    rms: float
    vertex_std: np.ndarray | None
    success: bool
    nfev: int


@dataclass(frozen=True)
class Filler:
    """A facet that no main face shows, refined as a free vector (dx, dz) in length units."""

    vector: tuple[float, float]


def _vectors(p: np.ndarray, is_face: np.ndarray) -> np.ndarray:
    """(n, 2) facet vectors from the parameters: faces (L, alpha [deg]), fillers (dx, dz)."""
    a = np.radians(p[1::2])
    return np.where(
        is_face[:, None],
        np.stack([p[0::2] * np.sin(a), -p[0::2] * np.cos(a)], axis=1),
        np.stack([p[0::2], p[1::2]], axis=1),
    )


def _vertices(w: np.ndarray) -> np.ndarray:
    return np.vstack([[0.0, 0.0], np.cumsum(w, axis=0)])


def _vertex_xz(p: np.ndarray, is_face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices' x and z (contiguous, from 0) of :func:`_vertices` (:func:`_vectors`),
    the same values without the (n, 2) arrays: the least squares' model calls it every
    evaluation."""
    first, second = p[0::2], p[1::2]
    a = np.radians(second)
    n = is_face.size
    x = np.zeros(n + 1)
    z = np.zeros(n + 1)
    np.cumsum(np.where(is_face, first * np.sin(a), first), out=x[1:])
    np.cumsum(np.where(is_face, -first * np.cos(a), second), out=z[1:])
    return x, z


def _vertex_jacobian(p: np.ndarray, is_face: np.ndarray) -> np.ndarray:
    """d(vertices)/d(parameters) as an ((n+1)·2, 2n) matrix (alpha in degrees); parameters
    interleaved per item: (L_k, alpha_k) for a face, (dx_k, dz_k) for a filler."""
    n = is_face.size
    J = np.zeros((n + 1, 2, 2 * n))
    for k in range(n):
        if is_face[k]:
            L, a = p[2 * k], np.radians(p[2 * k + 1])
            J[k + 1 :, :, 2 * k] = [np.sin(a), -np.cos(a)]
            J[k + 1 :, :, 2 * k + 1] = L * np.array([np.cos(a), np.sin(a)]) * np.pi / 180.0
        else:
            J[k + 1 :, 0, 2 * k] = 1.0
            J[k + 1 :, 1, 2 * k + 1] = 1.0
    return J.reshape((n + 1) * 2, 2 * n)


def refine_profile(
    V,
    step_deg,
    faces,
    noise,
    uncertainty=True,
    max_nfev=60,
    stop: float | None = None,
    hold_known: bool = False,
) -> RefineResult:
    """Refine the facets ``faces`` (in profile order; objects with ``length``, ``alpha_deg`` and
    ``h_deg``, or :class:`Filler`) against the grid ``V`` (NaN = not measured).

    ``hold_known`` (exact data): keep what the data already fix exactly — the length of a face
    seen whole (``partial`` false: d(h) is its length) and the normal of a face whose grazing
    lines fixed it (``alpha_refined``). Left free, those only give the fit directions in which
    to wander (V is not smooth where a shadow changes its caster), and the normals known only
    to their bins are then not found.

    ``stop``: a work level (units) of the active work budget (estimation.budget) at which the fit
    stops and keeps the best point evaluated so far; every evaluation of the model is charged to
    that budget, so where it stops depends on the work done, never on the clock (only the
    budget's wall-clock guard, when it fires, stops it too)."""
    ii, jj = np.indices(V.shape)
    is_face = np.array([not isinstance(f, Filler) for f in faces])
    main = [f for f in faces if not isinstance(f, Filler)]
    # only the samples of the faces' half-vector bins can change: a face stays in its bin. A
    # filler must stay unseen: the model's V outside those bins (measured there as nothing but
    # noise) enters as one more residual, its norm — the same sum of squares as every sample
    # there, at the cost of one row
    bins = np.array([int(round(2 * f.h_deg / step_deg)) for f in main])
    mask = np.isfinite(V) & np.isin(ii + jj + 2, bins)
    outside = (np.isfinite(V) & ~mask) if not is_face.all() else None
    data = V[mask]
    sel = np.flatnonzero(mask)  # the same samples, as flat indices (a take is cheaper)
    floor, rel = noise
    top = float(np.nanmax(V))
    sigma = np.sqrt(floor**2 + (rel * np.abs(data)) ** 2 + (1e-6 * top) ** 2)
    sigma0 = float(np.sqrt(floor**2 + (1e-6 * top) ** 2))
    n = len(faces)
    scale = float(sum(f.length for f in main)) / max(len(main), 1)
    half = step_deg / 4.0
    eps = 1e-7 * step_deg
    x0, lo, hi, diff = (np.empty(2 * n) for _ in range(4))
    for k, f in enumerate(faces):
        if isinstance(f, Filler):
            x0[2 * k : 2 * k + 2] = f.vector
            lo[2 * k : 2 * k + 2] = (1e-9 * scale, -np.inf)
            hi[2 * k : 2 * k + 2] = (np.inf, np.inf)
            diff[2 * k : 2 * k + 2] = 1e-6 * scale
        else:
            x0[2 * k : 2 * k + 2] = (f.length, f.alpha_deg)
            lo[2 * k : 2 * k + 2] = (1e-9 * scale * len(main), f.h_deg - half + eps)
            hi[2 * k : 2 * k + 2] = (np.inf, f.h_deg + half - eps)
            diff[2 * k : 2 * k + 2] = (1e-6 * scale, 1e-4 * step_deg)
    x0 = np.clip(x0, lo, hi)
    free = np.ones(2 * n, bool)
    if hold_known:
        for k, f in enumerate(faces):
            if not isinstance(f, Filler):
                free[2 * k] = bool(getattr(f, "partial", True))
                free[2 * k + 1] = not getattr(f, "alpha_refined", False)
    if not free.any():
        free[:] = True  # nothing to fit: let the fit confirm the start (uncertainty needs it)
    full_p = x0.copy()

    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))

    def model(q):
        # visible_measure of the profile, without making one: every length is positive and
        # every face's normal inside its bin (a filler's dx is bounded above 0), so x increases
        p = full_p.copy()
        p[free] = q
        x, z = _vertex_xz(p, is_face)
        return grid_visible(x, z, sin_phi, cos_phi, past, float(step_deg))

    best = {"cost": np.inf, "p": x0[free]}
    budget = work.current()
    # an evaluation: its forward model, and the residual's rows times the free parameters for
    # the least squares' linear algebra (a Jacobian of p columns costs p evaluations and
    # O(rows·p²) algebra: O(rows·p) an evaluation; estimation.budget.ROW_UNITS)
    eval_units = (
        work.EVAL_UNITS
        + work.forward_cost(n, sin_phi.size)
        + data.size * (1 + int(free.sum())) * work.ROW_UNITS
    )
    if budget is not None:
        budget.charge(work.FIT_CELL_UNITS * V.size)

    def residual(q):
        if budget is not None:
            if stop is not None and budget.past(stop):
                raise _OutOfTime(q)
            budget.charge(eval_units)
        Vm = model(q)
        r = (Vm.ravel().take(sel) - data) / sigma
        if outside is not None:
            r = np.append(r, masked_rss(Vm, V, outside) / sigma0)
        cost = linalg.dot(r, r)
        if cost < best["cost"]:
            best["cost"], best["p"] = cost, q.copy()
        return r

    exact = floor == 0 and rel == 0
    # exact data must be matched to 1e-6 of max V: the default tolerances (1e-8 on the cost)
    # stop short of that; give it tight ones and more evaluations (the budget still bounds it),
    # and a second start from where the first stopped (fresh damping) when it stopped short
    tols = {"ftol": 1e-15, "xtol": 1e-15, "gtol": 1e-15} if exact else {}
    done = None
    start = x0[free]
    for _ in range(2 if exact else 1):
        try:
            fit = least_squares_box(
                residual,
                start,
                lo[free],
                hi[free],
                diff[free],
                max_nfev=max_nfev * 3 if exact else max_nfev,
                **tols,
            )
        except _OutOfTime:
            break
        if done is None or fit.cost < done.cost:
            done = fit
        if not exact or float(np.max(np.abs(fit.fun))) <= 1.0:  # r in units of 1e-6 of max V
            break
        start = fit.x
    if done is not None and 2.0 * done.cost <= best["cost"] * (1 + 1e-12):
        fit = done
        q, jac, fun, ok, nfev = fit.x, fit.jac, fit.fun, bool(fit.success), int(fit.nfev)
    else:
        # out of time: keep the best point evaluated so far, not the start
        q, jac, fun, ok, nfev = best["p"], None, None, False, 0
        uncertainty = False
    p = full_p.copy()
    p[free] = q
    w = _vectors(p, is_face)
    v = _vertices(w)
    prof = Profile(v[:, 0], v[:, 1])
    Vm = visible_measure(prof, step_deg)
    full = np.isfinite(V)
    r = Vm[full] - V[full]  # over every measured sample, like the caller's residual
    vstd = None
    if uncertainty and jac is not None:
        dof = max(data.size - int(free.sum()), 1)
        chi2 = linalg.dot(fun, fun) / dof
        cov = np.zeros((2 * n, 2 * n))  # held parameters: known exactly
        cov[np.ix_(free, free)] = linalg.pinv_sym(linalg.gram(jac)) * (
            chi2 if exact else max(chi2, 1.0)
        )
        Jv = _vertex_jacobian(p, is_face)
        var = np.sum(linalg.matmul(Jv, cov) * Jv, axis=1)  # diag(Jv cov Jvᵀ)
        if np.all(np.isfinite(var)):
            vstd = np.sqrt(np.clip(var, 0, None)).reshape(n + 1, 2)
    lengths = np.hypot(w[:, 0], w[:, 1])
    alphas = np.degrees(np.arctan2(w[:, 0], -w[:, 1]))
    return RefineResult(prof, lengths, alphas, Vm, float(np.sqrt(np.mean(r**2))), vstd, ok, nfev)


class _OutOfTime(Exception):
    pass
