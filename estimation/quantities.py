"""The three in-plane quantities and the maps between them and the visible measure V.

A measured in-plane slice is one of (docs/conventions.md §3; derived in docs/brdf3d.md):

- ``visible``: V itself (the paper's f_r), in the profile's length unit;
- ``brdf``: the flatland BRDF of a sample whose cross-section is the profile (1/rad),
      f2 = F(θd) · V · cos θd / (W · sin φi · sin φr · Δ);
- ``brdf3d``: the in-plane slice of the 3-D BRDF (1/sr) of an *isotropic* surface whose sections
  are the profile,
      f3 = f2 · R(tan θh) / (2 · cos θd · cos θh),
  with θh = h − 90° the half vector's zenith angle and R(p) = P22(p, 0)/P2(p) the isotropic
  surface's out-of-plane factor (estimation.slope_law): a Gaussian scale mixture fitted to the
  profile's slopes, or 1/(√(2π) σ) of its rms slope σ (Gaussian slopes, exact; and every profile
  of fewer than 64 facets). The Jacobians are 1/(4 cos θd) in 3-D and 1/2 in flatland, and
  Smith's 3-D shadowing of in-plane directions equals the flatland shadowing of the section (it
  depends only on the slope marginal in the view's azimuth).

θd = (φi − φr)/2 (light to facet normal), Δ = the step in radians (the detector's acceptance),
W the profile's width, F the unpolarised Fresnel reflectance (``n`` None: F = 1, real: a
dielectric, complex: a metal). All angles in degrees; arrays broadcast.

A Lambertian part of albedo ρ has f3 = ρ/π and f2 = ρ/2 (its flatland form: ∫ f2 cos θo dθo = ρ);
:func:`lambert_shape` gives it in each quantity, for ρ = 1.
"""

from __future__ import annotations

import numpy as np

from estimation.errors import InputError
from estimation.fresnel import fresnel_reflectance
from estimation.profile import Profile
from estimation.slope_law import SlopeLaw, profile_slope_law

QUANTITIES = ("visible", "brdf", "brdf3d")
UNITS = {"visible": "length unit of the profile", "brdf": "1/rad", "brdf3d": "1/sr"}
_ROOT_2PI = float(np.sqrt(2.0 * np.pi))


def rms_slope(profile: Profile) -> float:
    """The profile's rms slope σ (dimensionless): sqrt(Σ dz²/dx / W), the slope's rms over x."""
    dx, dz = profile.dx, profile.dz
    return float(np.sqrt(np.sum(dz * dz / dx) / profile.width))


def quantity_factor(
    quantity: str,
    phi_i_deg,
    phi_r_deg,
    step_deg: float,
    width: float = 1.0,
    n=None,
    sigma: float | None = None,
    law: SlopeLaw | None = None,
):
    """K with ``quantity = K · V`` at (φi, φr) (degrees), for a profile of width ``width``,
    refractive index ``n`` and (for ``brdf3d``) the slope law ``law`` of the isotropic surface
    (estimation.slope_law), or the Gaussian law of rms slope ``sigma``."""
    if quantity not in QUANTITIES:
        raise InputError(f"unknown quantity {quantity!r} (one of {', '.join(QUANTITIES)})")
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    if quantity == "visible":
        return np.ones(np.broadcast(pi, pr).shape)
    theta_d = 0.5 * (pi - pr)
    delta = np.radians(step_deg)
    F = fresnel_reflectance(theta_d, n)
    f2 = F * np.cos(theta_d) / (width * np.sin(pi) * np.sin(pr) * delta)
    if quantity == "brdf":
        return f2
    cos_h = np.sin(0.5 * (pi + pr))  # cos θh, θh = h − 90°
    if law is not None and not law.gaussian:
        p = -np.cos(0.5 * (pi + pr)) / cos_h  # tan θh: the half vector's in-plane slope
        return f2 * law.ratio(p) / (2.0 * np.cos(theta_d) * cos_h)
    if law is not None:
        sigma = float(law.s[0])
    if sigma is None or not sigma > 0:
        raise InputError("brdf3d needs the profile's rms slope (a flat profile has none)")
    return f2 / (2.0 * np.cos(theta_d) * _ROOT_2PI * sigma * cos_h)


def lambert_shape(quantity: str, phi_i_deg, phi_r_deg, step_deg: float):
    """A Lambertian surface of albedo 1 in ``quantity`` at (φi, φr): 1/π (brdf3d), 1/2 (brdf),
    and for ``visible`` the V of a flatland f2 = 1/2 on unit width with F = 1."""
    shape = np.broadcast(np.asarray(phi_i_deg), np.asarray(phi_r_deg)).shape
    if quantity == "brdf3d":
        return np.full(shape, 1.0 / np.pi)
    if quantity == "brdf":
        return np.full(shape, 0.5)
    return 0.5 / quantity_factor("brdf", phi_i_deg, phi_r_deg, step_deg, 1.0, None)


def profile_quantity(
    profile: Profile,
    V,
    phi_i_deg,
    phi_r_deg,
    step_deg: float,
    quantity: str,
    n=None,
    diffuse_albedo: float = 0.0,
):
    """The quantity of ``profile`` from its V at (φi, φr), plus a Lambertian part of albedo
    ``diffuse_albedo`` (0 for a pure facet surface)."""
    law = profile_slope_law(profile) if quantity == "brdf3d" else None
    if law is not None and not law.s[0] > 0:
        raise InputError("brdf3d needs the profile's rms slope (a flat profile has none)")
    K = quantity_factor(quantity, phi_i_deg, phi_r_deg, step_deg, profile.width, n, law=law)
    out = K * np.asarray(V, dtype=float)
    if diffuse_albedo:
        out = out + diffuse_albedo * lambert_shape(quantity, phi_i_deg, phi_r_deg, step_deg)
    return out


def describe_index(n) -> str:
    """The refractive index as the report names it."""
    if n is None:
        return "ideal mirror (F = 1)"
    c = complex(n)
    if c.imag == 0:
        return f"dielectric n = {c.real:g}"
    return f"metal n = {c.real:g}{c.imag:+g}j"
