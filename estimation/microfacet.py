"""Standard analytic microfacet BRDFs, sliced in the plane of incidence: data that our own
flatland forward model did not make, sampled as a lab would.

    f(ωi, ωo) = F(θd) · D(θh) · G2(θi, θo) / (4 cos θi cos θo) + ρ/π        (1/sr)

- Beckmann: D = exp(−tan²θh/α²) / (π α² cos⁴θh), Smith Λ(a) = (erf a − 1)/2 + e^{−a²}/(2a√π),
  a = 1/(α tan θ); the rms slope per direction is σ = α/√2.
- GGX (Trowbridge–Reitz): D = α² / (π cos⁴θh (α² + tan²θh)²), Λ = (√(1 + α² tan²θ) − 1)/2.
- G2 = 1/(1 + Λ(θi) + Λ(θo)) (Smith, height-correlated; Heitz 2014).
- F: unpolarised Fresnel of index n (complex for a metal; None: 1).

In-plane angles in this project's convention (docs/conventions.md §3): light at zenith θi on the −x
side, detector at signed zenith θo toward +x: φi = 90 + θi, φr = 90 − θo; θh = h − 90°,
h = (φi + φr)/2, θd = (φi − φr)/2.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf

from estimation.fresnel import fresnel_reflectance


def _lambda(model: str, alpha: float, theta):
    t = np.abs(np.tan(theta))
    if model == "beckmann":
        with np.errstate(divide="ignore", invalid="ignore"):
            a = 1.0 / (alpha * t)
            lam = (erf(a) - 1.0) / 2.0 + np.exp(-a * a) / (2.0 * a * np.sqrt(np.pi))
        return np.where(t > 1e-12, lam, 0.0)
    if model == "ggx":
        return (np.sqrt(1.0 + (alpha * t) ** 2) - 1.0) / 2.0
    raise ValueError(f"unknown microfacet model {model!r} (beckmann or ggx)")


def ndf(model: str, alpha: float, theta_h):
    """D(θh) (1/sr), normalised: ∫ D cos θh dω = 1."""
    c = np.cos(theta_h)
    t2 = np.tan(theta_h) ** 2
    if model == "beckmann":
        return np.exp(-t2 / alpha**2) / (np.pi * alpha**2 * c**4)
    if model == "ggx":
        return alpha**2 / (np.pi * c**4 * (alpha**2 + t2) ** 2)
    raise ValueError(f"unknown microfacet model {model!r} (beckmann or ggx)")


def inplane_brdf(
    model: str,
    alpha: float,
    phi_i_deg,
    phi_r_deg,
    n=None,
    diffuse_albedo: float = 0.0,
):
    """The 3-D BRDF (1/sr) of an isotropic microfacet surface at in-plane (φi, φr) (degrees,
    this project's convention), plus a Lambertian part of albedo ``diffuse_albedo``."""
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    ti = np.pi / 2 - pi  # signed zenith angles toward +x
    to = np.pi / 2 - pr
    th = 0.5 * (pi + pr) - np.pi / 2
    td = 0.5 * (pi - pr)
    G = 1.0 / (1.0 + _lambda(model, alpha, ti) + _lambda(model, alpha, to))
    F = fresnel_reflectance(td, n)
    f = F * ndf(model, alpha, th) * G / (4.0 * np.cos(ti) * np.cos(to))
    return f + diffuse_albedo / np.pi


def mixture_inplane_brdf(components, phi_i_deg, phi_r_deg, n=None, diffuse_albedo: float = 0.0):
    """The 3-D in-plane BRDF (1/sr) of an isotropic surface whose slope distribution is the
    mixture Σ w_k P_k of microfacet laws ``components`` = [(model, α, w), ...] (Σ w = 1), with
    its exact Smith shadowing: D and Λ are both linear in the slope density, so
    D = Σ w_k D_k and Λ = Σ w_k Λ_k (Heitz 2014, eq. 72), G2 = 1/(1 + Λ(θi) + Λ(θo)); several
    scales of roughness at once (a near-specular core on long wings)."""
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    ti, to = np.pi / 2 - pi, np.pi / 2 - pr
    th, td = 0.5 * (pi + pr) - np.pi / 2, 0.5 * (pi - pr)
    total = float(sum(w for _, _, w in components))
    if not abs(total - 1.0) < 1e-9:
        raise ValueError(f"mixture weights must add up to 1, got {total}")
    D = sum(w * ndf(m, a, th) for m, a, w in components)
    lam_i = sum(w * _lambda(m, a, ti) for m, a, w in components)
    lam_o = sum(w * _lambda(m, a, to) for m, a, w in components)
    G = 1.0 / (1.0 + lam_i + lam_o)
    f = fresnel_reflectance(td, n) * D * G / (4.0 * np.cos(ti) * np.cos(to))
    return f + diffuse_albedo / np.pi


def lab_slice(
    model: str,
    alpha: float,
    step_deg: float,
    incidences_deg,
    n=None,
    diffuse_rel: float = 0.0,
    noise_rel: float = 0.0,
    noise_abs_rel: float = 0.0,
    seed: int = 0,
    max_zenith_deg: float = 85.0,
    min_separation_deg: float = 0.0,
    diffuse_albedo: float | None = None,
):
    """Rows (θi, θo, f) of a lab-style in-plane measurement: light at the zenith angles
    ``incidences_deg`` (−x side), the detector every ``step_deg`` over signed zenith angles
    |θo| ≤ ``max_zenith_deg``, a Lambertian floor of ``diffuse_rel`` × the largest facet value,
    multiplicative noise ``noise_rel`` and additive ``noise_abs_rel`` × the largest value.
    ``model`` "mixture": ``alpha`` is the components of :func:`mixture_inplane_brdf`;
    ``diffuse_albedo`` (if given) is the floor's albedo itself, in place of ``diffuse_rel``.
    Returns three arrays (degrees, degrees, 1/sr)."""
    rng = np.random.default_rng(seed)
    k = int(np.floor(max_zenith_deg / step_deg))
    theta_o = step_deg * np.arange(-k, k + 1)
    ti, to = np.meshgrid(np.asarray(incidences_deg, float), theta_o, indexing="ij")
    keep = np.abs((90 + ti) - (90 - to)) >= min_separation_deg
    ti, to = ti[keep], to[keep]
    if model == "mixture":
        f = mixture_inplane_brdf(alpha, 90 + ti, 90 - to, n)
    else:
        f = inplane_brdf(model, alpha, 90 + ti, 90 - to, n)
    top = float(np.max(f))
    rho = diffuse_rel * top * np.pi if diffuse_albedo is None else float(diffuse_albedo)
    f = f + rho / np.pi
    if noise_rel or noise_abs_rel:
        f = f * (1 + noise_rel * rng.standard_normal(f.shape))
        f = f + noise_abs_rel * top * rng.standard_normal(f.shape)
    return ti, to, f


def slice_grid(theta_i, theta_o, values, step_deg: float) -> np.ndarray:
    """A lab slice (signed zenith angles θi, θo in degrees, as :func:`lab_slice` gives them) on
    the estimator's (φi, φr) grid, NaN where not measured: φi = 90 + θi, φr = 90 − θo
    (docs/conventions.md §3), as ``estimate`` reads a CSV of theta_i_deg,theta_o_deg,value."""
    from estimation.csvio import BrdfTable

    ti, to = np.asarray(theta_i, dtype=float), np.asarray(theta_o, dtype=float)
    table = BrdfTable(90.0 + ti, 90.0 - to, np.asarray(values, dtype=float),
                      np.full(ti.size, 90.0), float(step_deg), "<lab slice>")  # fmt: skip
    return table.to_grid()
