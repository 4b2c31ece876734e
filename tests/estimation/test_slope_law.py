"""The out-of-plane factor R(p) = P22(p, 0)/P2(p) of the isotropic surface behind a section
(estimation.slope_law, docs/brdf3d.md), against closed forms: Gaussian slopes (R constant,
1/(√(2π)σ)) and GGX slopes (R = (2/(πα))/√(1 + p²/α²), Walter et al. 2007)."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.forward import visible_measure
from estimation.microfacet import inplane_brdf
from estimation.profile import Profile
from estimation.quantities import profile_quantity, rms_slope
from estimation.rough import build_structure, structure_profile
from estimation.slope_law import MIN_FACETS_FOR_DENSITY, profile_slope_law

ROOT_2PI = np.sqrt(2 * np.pi)


def profile_of_density(density, step: float, n: int = 1900) -> Profile:
    """A stationary profile whose per-bin lengths follow the slope density ``density(p)``
    (length per half-vector bin ∝ P2(tan θh)/cos³θh, normals within 80° of the zenith)."""
    g = int(round(180 / step)) - 1
    th = np.radians(np.arange(2 * g + 2) * step / 2 - 90)
    ok = np.abs(np.degrees(th)) < 80
    d = np.where(ok, density(np.tan(th)) / np.cos(th) ** 3, 0.0)
    d[d < 1e-6 * d.max()] = 0
    st = build_structure(d, step, n, n + 400, ("stationary", 4.0), 0)
    return structure_profile(st, d)


def _ggx_marginal(alpha: float):
    return lambda p: (1 + (p / alpha) ** 2) ** -1.5


def test_gaussian_slopes_give_the_constant_ratio_of_their_rms_slope():
    sigma = 0.2
    prof = profile_of_density(lambda p: np.exp(-(p**2) / (2 * sigma**2)), 0.5)
    law = profile_slope_law(prof)
    p = np.linspace(0, 2 * sigma, 9)
    want = 1 / (ROOT_2PI * rms_slope(prof))
    assert np.max(np.abs(law.ratio(p) / want - 1)) < 0.05


@pytest.mark.parametrize("alpha", [0.1, 0.3])
def test_ggx_slopes_give_ggx_ratio_not_the_gaussian_one(alpha):
    prof = profile_of_density(_ggx_marginal(alpha), 0.5)
    law = profile_slope_law(prof)
    p = np.linspace(0, 3 * alpha, 13)
    want = (2 / (np.pi * alpha)) / np.sqrt(1 + (p / alpha) ** 2)
    err = np.abs(law.ratio(p) / want - 1)
    assert np.max(err) < 0.15
    # the Gaussian law of the same profile is off by far more (a heavy tail inflates σ)
    gauss = 1 / (ROOT_2PI * rms_slope(prof))
    assert np.max(np.abs(gauss / want - 1)) > 3 * np.max(err)


def test_few_facets_get_the_gaussian_law_of_their_rms_slope():
    n = MIN_FACETS_FOR_DENSITY - 1
    rng = np.random.default_rng(3)
    dx = np.full(n, 1.0 / n)
    dz = 0.3 * rng.standard_normal(n) * dx
    prof = Profile(np.concatenate(([0.0], np.cumsum(dx))), np.concatenate(([0.0], np.cumsum(dz))))
    law = profile_slope_law(prof)
    assert law.gaussian
    assert law.ratio(0.7) == pytest.approx(1 / (ROOT_2PI * rms_slope(prof)), rel=1e-12)


@pytest.mark.parametrize(
    "model, alpha, density",
    [
        # Beckmann α: Gaussian slopes of rms α/√2 per direction
        ("beckmann", 0.1 * np.sqrt(2), lambda p: np.exp(-(p**2) / (2 * 0.1**2))),
        ("ggx", 0.15, _ggx_marginal(0.15)),
    ],
)
def test_brdf3d_map_matches_the_closed_form_where_nothing_is_shadowed(model, alpha, density):
    """f3 of a profile with Beckmann or GGX slopes (docs/brdf3d.md) against the model's closed
    form near normal incidence (G ≈ 1): the map's Jacobians and D3/D2 = R(tan θh)/cos θh. With
    the Gaussian law the GGX case misses by tens of per cent on the lobe's flanks."""
    step = 0.5
    prof = profile_of_density(density, step)
    if model == "beckmann":
        assert rms_slope(prof) == pytest.approx(0.1, rel=0.02)
    phi = step * np.arange(1, int(180 / step))
    V = visible_measure(prof, step)
    PI, PR = np.meshgrid(phi, phi, indexing="ij")
    f3 = profile_quantity(prof, V, PI, PR, step, "brdf3d")
    i = int(round(100 / step)) - 1  # light 10° from the zenith
    j = np.flatnonzero((phi > 66) & (phi < 88))  # the lobe, detector 2°–24° on the far side
    want = inplane_brdf(model, alpha, phi[i], phi[j])
    # the profile's bins hold a finite number of facets: compare the lobe, not one sample
    rel = np.linalg.norm(f3[i, j] - want) / np.linalg.norm(want)
    assert rel < (0.05 if model == "beckmann" else 0.08)
