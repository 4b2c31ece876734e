"""The out-of-plane factor of an isotropic surface whose sections have a profile's slopes.

The in-plane slice of the 3-D BRDF of an isotropic surface (docs/brdf3d.md) needs, at the half
vector's in-plane slope p = tan θh, the ratio

    R(p) = P22(p, 0) / P2(p)      (1/slope unit)

of the joint slope density on the plane's line q = 0 to the section's slope density. For an
isotropic surface P2 is the Abel transform of the radial density, so P2 fixes R. Two laws:

- **Gaussian** (the profile's rms slope σ): R = 1/(√(2π) σ), exact for Gaussian slopes and used
  for profiles of fewer than :data:`MIN_FACETS_FOR_DENSITY` facets, whose few slopes are no
  density.
- **Gaussian scale mixture** fitted to the profile's slopes: P2(p) = Σ_j w_j N(p; 0, σ_j), the
  isotropic surface P22 = Σ_j w_j N2(p, q; σ_j) (every Gaussian's Abel pair), so

      R(p) = Σ_j w_j N(p; σ_j) / (√(2π) σ_j)  /  Σ_j w_j N(p; σ_j).

  Scale mixtures of Gaussians hold Beckmann (one width), Student-t slopes and GGX (ν = 2; there
  R(p) = (2/(πα)) / √(1 + p²/α²), Walter et al. 2007) and every completely monotone radial law:
  the common microfacet distributions. The weights come from non-negative least squares on the
  profile's (|p|, dx-weighted) distribution function at fixed probability levels, so the same
  profile gives the same law everywhere.

Slopes are dimensionless (dz/dx); the profile's facets weigh by their horizontal extent dx.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf, logsumexp

from estimation import linalg
from estimation.profile import Profile

#: the fewest facets whose slopes are fitted as a density (fewer: the Gaussian law of σ)
MIN_FACETS_FOR_DENSITY = 64
#: widths of the mixture, log-spaced from WIDTH_SPAN[0]·σ to WIDTH_SPAN[1]·max|p|
N_WIDTHS = 24
WIDTH_SPAN = (0.1, 2.0)
#: probability levels at which the distribution function is fitted
N_LEVELS = 128
_ROOT_2PI = float(np.sqrt(2.0 * np.pi))


@dataclass(frozen=True)
class SlopeLaw:
    """R(p) = P22(p, 0)/P2(p) of an isotropic surface: weights ``w`` of Gaussian widths ``s``
    (a single width is the Gaussian law)."""

    s: np.ndarray  # (J,) widths (rms slopes) of the mixture's Gaussians
    w: np.ndarray  # (J,) their weights, summing to 1

    @property
    def gaussian(self) -> bool:
        return self.s.size == 1

    def ratio(self, p) -> np.ndarray:
        """R at slope(s) ``p`` (dimensionless), in 1/slope unit."""
        p = np.asarray(p, dtype=float)
        if self.gaussian:
            return np.full(p.shape, 1.0 / (_ROOT_2PI * float(self.s[0])))
        # log of w_j N(p; σ_j), then a softmax over j (no underflow at steep p)
        lw = np.log(self.w)[:, None] - 0.5 * (p.reshape(-1)[None, :] / self.s[:, None]) ** 2
        lw = lw - np.log(self.s)[:, None]
        post = np.exp(lw - logsumexp(lw, axis=0, keepdims=True))
        r = np.sum(post / (_ROOT_2PI * self.s[:, None]), axis=0)
        return r.reshape(p.shape)

    def gain(self, p) -> np.ndarray:
        """√(2π)·R(p): the factor by which the brdf3d map of unit rms slope is multiplied
        (1/σ for the Gaussian law)."""
        return _ROOT_2PI * self.ratio(p)


def gaussian_law(sigma: float) -> SlopeLaw:
    """The Gaussian law of rms slope ``sigma``."""
    return SlopeLaw(np.array([float(sigma)]), np.array([1.0]))


def profile_slope_law(profile: Profile) -> SlopeLaw:
    """The slope law of the isotropic surface whose sections have ``profile``'s slopes (see the
    module doc). A profile of fewer than MIN_FACETS_FOR_DENSITY facets, or one whose slopes the
    mixture cannot resolve, gets the Gaussian law of its rms slope."""
    dx, dz = profile.dx, profile.dz
    sigma = float(np.sqrt(np.sum(dz * dz / dx) / profile.width))  # as quantities.rms_slope
    ok = dx > 0
    p = np.abs(dz[ok] / dx[ok])
    wx = dx[ok]
    if wx.size < MIN_FACETS_FOR_DENSITY or not (0 < sigma < np.inf):
        return gaussian_law(sigma)
    order = np.argsort(p, kind="stable")
    p, wx = p[order], wx[order]
    cdf = (np.cumsum(wx) - 0.5 * wx) / np.sum(wx)
    levels = (np.arange(N_LEVELS) + 0.5) / N_LEVELS
    t = np.interp(levels, cdf, p)
    s = np.geomspace(WIDTH_SPAN[0] * sigma, WIDTH_SPAN[1] * max(float(p[-1]), sigma), N_WIDTHS)
    A = erf(t[:, None] / (np.sqrt(2.0) * s[None, :]))  # CDF of |p| of each width
    big = 10.0 * np.sqrt(N_LEVELS)  # Σ w = 1, held firmly
    A = np.vstack([A, big * np.ones(N_WIDTHS)])
    b = np.concatenate([levels, [big]])
    w, _ = linalg.nnls(A, b, maxiter=50 * N_WIDTHS)
    keep = w > 1e-9 * w.sum()
    if not keep.any():
        return gaussian_law(sigma)
    w = w[keep] / w[keep].sum()
    return SlopeLaw(s[keep], w)
