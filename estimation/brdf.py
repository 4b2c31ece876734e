"""The flatland BRDF from the visible measure V and back (CONVENTIONS.md §3).

    f(phi_i, phi_r) = F(theta_d) · V · cos(theta_d) / (W · sin phi_i · sin phi_r · Δ)

theta_d = phi_i − h = (phi_i − phi_r)/2 is the angle between the light and the facet normal,
W the profile's horizontal width, Δ the step in radians (the detector's acceptance). Units of f:
1/rad. Derivation (power reflected by the lit-and-seen facets, E·F·V·cos θd, divided by the
irradiance E·sin phi_i·W on the sample and by the solid angle sin phi_r·Δ): docs/forward-model.md.
"""

from __future__ import annotations

import numpy as np

from estimation.fresnel import fresnel_reflectance


def brdf_factor(phi_i_deg, phi_r_deg, step_deg: float, width: float, n=None):
    """The factor K with f = K · V (1/rad per length unit), broadcasting over the angles."""
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    theta_d = 0.5 * (pi - pr)
    delta = np.radians(step_deg)
    F = fresnel_reflectance(theta_d, n)
    return F * np.cos(theta_d) / (width * np.sin(pi) * np.sin(pr) * delta)


def brdf_from_visible(V, phi_i_deg, phi_r_deg, step_deg: float, width: float, n=None):
    """Flatland BRDF f (1/rad) from V (length unit of ``width``)."""
    return np.asarray(V, dtype=float) * brdf_factor(phi_i_deg, phi_r_deg, step_deg, width, n)


def visible_from_brdf(f, phi_i_deg, phi_r_deg, step_deg: float, width: float = 1.0, n=None):
    """V from a flatland BRDF f (1/rad): the inverse of :func:`brdf_from_visible`. With the
    width unknown (any measured BRDF), ``width = 1`` gives V per unit width. F and cos θd are
    divided out here, before any maximum is taken (the estimator's eq. 11 needs V, not f)."""
    return np.asarray(f, dtype=float) / brdf_factor(phi_i_deg, phi_r_deg, step_deg, width, n)
