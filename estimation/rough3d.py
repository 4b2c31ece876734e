"""A 3-D realisation of rough cross-sections: a height field with the planes' slope statistics.

When the planes' estimates are statistical realisations (the rough regime, docs/rough-regime.md:
~2000 facets ordered by a random process, no occluders), their vertices are not points of one
surface: registering and lofting them would join unrelated random profiles. What the data fix
is each plane's **slope distribution** (and, with the brdf3d map, that of the isotropic surface
it stands for: docs/brdf3d.md). The 3-D structure is then a *realisation* of those statistics: a
height field z[j, i] at (i·dx, j·dy) whose directional slope distribution along each plane's
direction is the plane's estimate (docs/assembly.md §7).

**Directions.** The brdf3d map reads a slice as measured in a plane through the normal, the
plane θ of CONVENTIONS.md §1 at θ = 90° being the xz plane. A plane θ is given the in-surface
direction d(ψ) = (cos ψ, sin ψ) with ψ = θ − 90° (from +x toward +y): the azimuth of a vertical
plane that the slice stands for. (A plane θ ≠ 90° of forward3d's geometry is tilted about x and
sees the facets of y-slope −cot θ; docs/assembly.md §7 says why that is not used here.)

**The law.** Each plane's section gives slopes s (dimensionless, weighted by dx) with rms σ_k.
Their shapes s/σ_k are pooled (each plane weighs alike) and fitted by the Gaussian scale mixture
of estimation.slope_law (P2(s) = Σ_j w_j N(s; 0, a_j), Σ_j w_j a_j² = 1), which is the
directional law of the isotropic surface P22 = Σ_j w_j N2(·; a_j). The directional variances
σ_k² fix a gradient covariance C (2×2): σ²(ψ) = dᵀCd = c0 + c1 cos 2ψ + c2 sin 2ψ, fitted by
weighted least squares (each σ_k² known to ±20 %) with a prior that keeps the anisotropy
moderate (planes 10° apart barely tell c0 from c1: their estimates' scatter would otherwise
become grooves), eigenvalues ≥ 0.25 of their mean.

**The synthesis** (deterministic, seed fixed): a Gaussian random field f(Ax) (white noise of
``numpy.random.default_rng(seed)`` filtered by a Gaussian spectrum, correlation length ``corr``
nodes, stretched by A = C^½/√(tr C/2) so that its gradients' covariance is ∝ C), modulated by a
smooth envelope whose levels take each mixture width over its weight's share of the area; then
``iterations`` rounds of: the gradient (p, q) by periodic forward differences, whitened by
C^-½; its magnitude rank-mapped onto the isotropic mixture's magnitude law
F(r) = 1 − Σ_j w_j exp(−r²/2a_j²) (capped at :data:`TAIL_CAP` × the sections' steepest
normalised slope — the widest width, fitted to a few facets, would otherwise put slopes among n²
nodes that no section holds — and rescaled to unit variance); its covariance made isotropic;
coloured back by C^½ and integrated again by least squares (Frankot–Chellappa with the
forward-difference operator: Z = (D̄x P + D̄y Q) / (|Dx|² + |Dy|²)). The result is a true height
field whose slopes follow the law as far as a gradient field can (the report gives, per plane
direction, the rms and kurtosis asked and realised).

Geometric optics is scale-free: the BRDF fixes slopes, not lengths, so the lateral size is the
profiles' unit width (W = 1, dx = 1/(n − 1)) and the correlation length (``corr`` nodes) is a
choice, not an estimate; heights follow from the slopes in the same unit.

Numbers: numpy's FFT (pocketfft, no CPU dispatch and no threads) and element-wise functions;
sorting is stable; the few least squares are order-fixed (estimation.linalg). Memory: about
20 arrays of n² float64 (≈ 10 MiB at n = 256); :data:`MAX_NODES_SIDE` bounds n.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation import linalg
from estimation.errors import InputError
from estimation.profile import Profile
from estimation.slope_law import SlopeLaw, profile_slope_law

#: default nodes per side of the realisation, and the most accepted
DEFAULT_NODES = 512
MAX_NODES_SIDE = 2048
#: default correlation length of the synthesis (nodes) and rounds of the slope mapping
DEFAULT_CORR = 6.0
DEFAULT_ITERATIONS = 12
#: relative accuracy of a plane's estimated rms slope (the rough regime: within ~10 %,
#: docs/rough-regime.md §7): its σ² is known to twice that
SLOPE_ACCURACY = 0.1
#: prior spread of the anisotropy (c1, c2) of the directional variance, relative to its mean
ANISOTROPY_PRIOR = 0.25
#: smallest eigenvalue of the gradient covariance kept, relative to their mean
MIN_EIGEN = 0.25
#: the realisation's steepest slope magnitude, in units of the sections' steepest (normalised)
TAIL_CAP = 1.5


def plane_azimuth(theta_deg: float) -> float:
    """ψ = θ − 90° (degrees): the in-surface direction that plane θ's slice stands for."""
    return float(theta_deg) - 90.0


def directional_slopes(z, dx: float, dy: float, psi_deg: float) -> np.ndarray:
    """Slopes along d(ψ) = (cos ψ, sin ψ) of every triangle of the height field (the split of
    estimation.forward3d: lower triangle gradient ((z10 − z00)/dx, (z11 − z10)/dy), upper
    ((z11 − z01)/dx, (z01 − z00)/dy)); each triangle has the same footprint, so an unweighted
    statistic is the area-weighted one. Dimensionless."""
    Z = np.asarray(z, float)
    z00, z10, z01, z11 = Z[:-1, :-1], Z[:-1, 1:], Z[1:, :-1], Z[1:, 1:]
    c, s = np.cos(np.radians(psi_deg)), np.sin(np.radians(psi_deg))
    lower = c * (z10 - z00) / dx + s * (z11 - z10) / dy
    upper = c * (z11 - z01) / dx + s * (z01 - z00) / dy
    return np.concatenate([lower.ravel(), upper.ravel()])


def slope_stats(slopes) -> dict:
    """rms and kurtosis (E s⁴ / (E s²)², 3 for a Gaussian) of slopes about zero."""
    s = np.asarray(slopes, float)
    m2 = float(np.mean(s * s))
    return {"rms": float(np.sqrt(m2)), "kurtosis": float(np.mean(s**4) / m2**2) if m2 else 0.0}


def pooled_law(profiles: list[Profile]) -> tuple[SlopeLaw, np.ndarray]:
    """The mixture law of the pooled, rms-normalised slopes of ``profiles`` (each weighs alike)
    and each profile's rms slope σ_k. Widths renormalised so that Σ w a² = 1."""
    dxs, dzs, sig = [], [], []
    for p in profiles:
        dx, dz = p.dx, p.dz
        s = float(np.sqrt(np.sum(dz * dz / dx) / p.width))
        if not (np.isfinite(s) and s > 0):
            raise InputError("a plane's cross-section is flat: it has no slope statistics")
        sig.append(s)
        dxs.append(dx / p.width)
        dzs.append(dz / (p.width * s))
    dx = np.concatenate(dxs)
    dz = np.concatenate(dzs)
    x = np.concatenate([[0.0], np.cumsum(dx)])
    z = np.concatenate([[0.0], np.cumsum(dz)])
    law = profile_slope_law(Profile(x, z))
    norm = float(np.sqrt(np.sum(law.w * law.s**2)))
    return SlopeLaw(law.s / norm, law.w.copy()), np.array(sig)


def gradient_covariance(psi_deg, sigma) -> np.ndarray:
    """C (2×2) with dᵀCd ≈ σ_k² along d(ψ_k): σ²(ψ) = c0 + c1 cos 2ψ + c2 sin 2ψ by weighted
    least squares — each plane's σ_k² known to 2·:data:`SLOPE_ACCURACY` of the mean σ² (the rough
    regime's rms slopes are good to ~10 %) — with a prior (c1, c2) ~ N(0, (:data:`ANISOTROPY_PRIOR`
    × mean σ²)²), so that planes a few degrees apart, which barely tell c0 from c1, do not make
    an extreme anisotropy out of their estimates' scatter; eigenvalues ≥ :data:`MIN_EIGEN` × their
    mean (an axis ratio of at most 2)."""
    psi = np.radians(np.asarray(psi_deg, float))
    v = np.asarray(sigma, float) ** 2
    mean = float(np.mean(v))
    wk = np.full(v.size, 1.0 / (2.0 * SLOPE_ACCURACY * mean))
    A = np.column_stack([np.ones_like(psi), np.cos(2 * psi), np.sin(2 * psi)]) * wk[:, None]
    lam = 1.0 / (ANISOTROPY_PRIOR * mean)
    A = np.vstack([A, [[0.0, lam, 0.0], [0.0, 0.0, lam]]])
    b = np.concatenate([v * wk, [0.0, 0.0]])
    c, _ = linalg.lstsq(A, b)
    C = np.array([[c[0] + c[1], c[2]], [c[2], c[0] - c[1]]])
    ev, vec = linalg.eigh(C)
    ev = np.maximum(ev, MIN_EIGEN * max(float(np.mean(ev)), 1e-6 * mean, 1e-300))
    return _from_eig(ev, vec)


def _from_eig(ev, vec) -> np.ndarray:
    out = np.zeros((2, 2))
    for k in range(2):
        out += ev[k] * np.outer(vec[:, k], vec[:, k])
    return out


def _sqrt_sym(C, power: float) -> np.ndarray:
    ev, vec = linalg.eigh(np.asarray(C, float))
    return _from_eig(np.maximum(ev, 0.0) ** power, vec)


def _magnitude_quantiles(law: SlopeLaw, levels: np.ndarray) -> np.ndarray:
    """Inverse of F(r) = 1 − Σ_j w_j exp(−r²/2a_j²) at ``levels`` (interpolated on a fine grid)."""
    r = np.linspace(0.0, 12.0 * float(law.s.max()), 40001)
    F = 1.0 - np.sum(law.w[:, None] * np.exp(-0.5 * (r[None, :] / law.s[:, None]) ** 2), axis=0)
    F = np.maximum.accumulate(F)
    return np.interp(levels, F, r)


def _spectrum(n: int, corr: float, Ainv: np.ndarray) -> np.ndarray:
    """exp(−|A⁻¹k|² corr²/4) on the rfft2 grid (k_y along axis 0, k_x along axis 1): the
    spectrum of f(Ax) for f of correlation ∝ exp(−r²/corr²)."""
    ky = (2.0 * np.pi * np.fft.fftfreq(n))[:, None]
    kx = (2.0 * np.pi * np.fft.rfftfreq(n))[None, :]
    ux = Ainv[0, 0] * kx + Ainv[0, 1] * ky
    uy = Ainv[1, 0] * kx + Ainv[1, 1] * ky
    return np.exp(-0.25 * (ux * ux + uy * uy) * corr * corr)


def _gaussian_field(rng, n: int, corr: float, Ainv: np.ndarray) -> np.ndarray:
    spec = _spectrum(n, corr, Ainv)
    g = np.fft.irfft2(np.fft.rfft2(rng.standard_normal((n, n))) * spec, s=(n, n))
    return g / float(np.sqrt(np.mean(g * g)))


def _integrate(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Least-squares height of periodic forward differences (p along axis 1, q along axis 0)."""
    n0, n1 = p.shape
    ex = np.exp(2j * np.pi * np.fft.rfftfreq(n1)) - 1.0  # forward difference along x
    ey = np.exp(2j * np.pi * np.fft.fftfreq(n0)) - 1.0
    Dx, Dy = ex[None, :], ey[:, None]
    den = np.abs(Dx) ** 2 + np.abs(Dy) ** 2
    den[0, 0] = 1.0
    Z = (np.conj(Dx) * np.fft.rfft2(p) + np.conj(Dy) * np.fft.rfft2(q)) / den
    Z[0, 0] = 0.0
    return np.fft.irfft2(Z, s=(n0, n1))


@dataclass
class Realisation:
    """The synthesised height field and how it was made (see the module docstring)."""

    z: np.ndarray  # (n, n) heights, length unit of the sections (unit width)
    dx: float
    dy: float
    law: SlopeLaw  # the pooled mixture (unit directional rms)
    covariance: np.ndarray  # C, the gradient covariance (slope²)
    planes: list[dict] = field(default_factory=list)  # per plane: asked and realised
    seed: int = 0
    corr_nodes: float = DEFAULT_CORR
    iterations: int = DEFAULT_ITERATIONS

    def report(self) -> dict:
        return {
            "kind": "height field: a realisation of the planes' slope statistics",
            "nodes": list(self.z.shape),
            "dx": self.dx,
            "dy": self.dy,
            "width": self.dx * (self.z.shape[1] - 1),
            "rms_height": float(np.sqrt(np.mean((self.z - self.z.mean()) ** 2))),
            "seed": self.seed,
            "correlation_length_nodes": self.corr_nodes,
            "iterations": self.iterations,
            "gradient_covariance": self.covariance.tolist(),
            "law": {"widths": self.law.s.tolist(), "weights": self.law.w.tolist()},
            "planes": self.planes,
        }


def check_nodes(n: int) -> int:
    if int(n) != n or not (8 <= n <= MAX_NODES_SIDE):
        raise InputError(
            f"the height field needs 8 to {MAX_NODES_SIDE} nodes a side, got {n!r} "
            f"(about {n * n * 8 * 20 / 2**20:.0f} MiB of work arrays at n = {n!r})"
        )
    return int(n)


def realise(
    thetas_deg,
    profiles: list[Profile],
    n: int = DEFAULT_NODES,
    corr: float = DEFAULT_CORR,
    seed: int = 0,
    iterations: int = DEFAULT_ITERATIONS,
) -> Realisation:
    """The height field of the planes' slope statistics (module docstring). ``profiles``: one
    cross-section per plane θ (any width; only slopes count)."""
    n = check_nodes(n)
    th = np.asarray(thetas_deg, float).ravel()
    if th.size != len(profiles) or th.size == 0:
        raise InputError(f"{th.size} plane angles for {len(profiles)} cross-sections")
    if not (np.isfinite(corr) and 0.5 <= corr <= n / 4):
        raise InputError(f"the correlation length must lie in [0.5, n/4] nodes, got {corr!r}")
    law, sigma = pooled_law(profiles)
    psi = np.array([plane_azimuth(t) for t in th])
    C = gradient_covariance(psi, sigma)
    Ch, Cih = _sqrt_sym(C, 0.5), _sqrt_sym(C, -0.5)
    # the base fields are f(Ax) with A = C^½ / √(tr C / 2): their gradients' covariance ∝ C
    Ainv = Cih * float(np.sqrt(0.5 * np.trace(C)))
    rng = np.random.default_rng(seed)
    g = _gaussian_field(rng, n, corr, Ainv)
    u = _gaussian_field(rng, n, 4.0 * corr, Ainv)
    # envelope: the widths (ascending) over their weights' share of the area, smoothed in log
    order = np.argsort(law.s, kind="stable")
    a, w = law.s[order], law.w[order]
    rank = np.empty(n * n)
    rank[np.argsort(u.ravel(), kind="stable")] = (np.arange(n * n) + 0.5) / (n * n)
    label = np.minimum(np.searchsorted(np.cumsum(w), rank), a.size - 1)
    loga = np.log(a[label]).reshape(n, n)
    loga = np.fft.irfft2(np.fft.rfft2(loga) * _spectrum(n, corr, Ainv), s=(n, n))
    z = np.exp(loga) * g
    levels = (np.arange(n * n) + 0.5) / (n * n)
    target = _magnitude_quantiles(law, levels)
    # no steeper than the sections hold (× TAIL_CAP): the mixture's widest width, fitted to a few
    # facets, would put slopes among n² nodes that no section has; then unit variance again
    smax = max(
        float(np.max(np.abs(p.dz / p.dx))) / sg for p, sg in zip(profiles, sigma, strict=True)
    )
    target = np.minimum(target, TAIL_CAP * smax)
    target *= float(np.sqrt(2.0 / np.mean(target * target)))
    for _ in range(int(iterations)):
        p = np.roll(z, -1, axis=1) - z
        q = np.roll(z, -1, axis=0) - z
        wp = Cih[0, 0] * p + Cih[0, 1] * q
        wq = Cih[1, 0] * p + Cih[1, 1] * q
        r = np.hypot(wp, wq).ravel()
        new = np.empty_like(r)
        new[np.argsort(r, kind="stable")] = target
        f = (new / np.where(r > 0, r, 1.0)).reshape(n, n)
        wp, wq = wp * f, wq * f
        # and its directions: the whitened gradient's covariance made isotropic (a realisation's
        # blobs of steep slope would otherwise favour a direction by chance)
        M = np.array([[np.mean(wp * wp), np.mean(wp * wq)], [np.mean(wp * wq), np.mean(wq * wq)]])
        T = _sqrt_sym(M, -0.5) * float(np.sqrt(0.5 * np.trace(M)))
        wp, wq = T[0, 0] * wp + T[0, 1] * wq, T[1, 0] * wp + T[1, 1] * wq
        z = _integrate(Ch[0, 0] * wp + Ch[0, 1] * wq, Ch[1, 0] * wp + Ch[1, 1] * wq)
    dx = 1.0 / (n - 1)
    z = (z - z.mean()) * dx  # heights in the unit of the width (slopes are p per node)
    rows = []
    for t, ps, sg, prof in zip(th, psi, sigma, profiles, strict=True):
        got = slope_stats(directional_slopes(z, dx, dx, ps))
        asked = _profile_kurtosis(prof)
        rows.append(
            {
                "theta_deg": float(t),
                "azimuth_deg": float(ps),
                "asked_rms_slope": float(sg),
                "asked_kurtosis": asked,
                "realised_rms_slope": got["rms"],
                "realised_kurtosis": got["kurtosis"],
                "rms_slope_error": got["rms"] / float(sg) - 1.0,
            }
        )
    return Realisation(z, dx, dx, law, C, rows, int(seed), float(corr), int(iterations))


def _profile_kurtosis(p: Profile) -> float:
    """Kurtosis of a profile's slopes weighted by dx: Σ dx s⁴ W / (Σ dx s²)²."""
    s = p.dz / p.dx
    m2 = float(np.sum(p.dx * s * s))
    return float(np.sum(p.dx * s**4) * p.width / m2**2) if m2 > 0 else 0.0


def rotated(z, dx: float, psi_deg: float) -> np.ndarray:
    """The field resampled (bilinear) on the largest square grid of the same spacing whose x
    axis lies along d(ψ): its plane θ = 90° is the original's vertical plane of azimuth ψ (what
    forward3d needs to compute a plane θ = ψ + 90° as this module reads it)."""
    from scipy.ndimage import map_coordinates

    Z = np.asarray(z, float)
    n = min(Z.shape)
    c, s = np.cos(np.radians(psi_deg)), np.sin(np.radians(psi_deg))
    m = int(np.floor((n - 1) / (abs(c) + abs(s)))) + 1
    centre = 0.5 * (np.array(Z.shape, float) - 1.0)
    u = np.arange(m) - 0.5 * (m - 1)
    U, V = np.meshgrid(u, u)  # U along the new x (columns), V along the new y (rows)
    X = centre[1] + c * U - s * V
    Y = centre[0] + s * U + c * V
    return map_coordinates(Z, [Y, X], order=1, mode="nearest")
