"""Virtual samples: the optical power a sample sends into the detector.

Derivation and conventions: docs/drivers-lamp-detector.md.

Flatland geometry (docs/conventions.md §1, §3): the beam overfills the sample of width W with an
irradiance E (W per unit length, measured perpendicular to the beam); the detector at phi_r
accepts a window of s = ``acceptance_deg`` in phi_r. Each sample answers
``power(phi_i_deg, phi_r_deg, theta_deg, *, irradiance, acceptance_deg) -> W`` (broadcasting
over arrays of angles):

- :class:`ProfileSample` — a cross-section of mirror facets:
  ``P = E · F(theta_d) · V(phi_i, phi_r) · cos(theta_d)`` with ``theta_d = (phi_i − phi_r)/2``
  and V the visible measure of the forward model (:func:`estimation.forward.visible_measure_at`,
  the facets with alpha in [h − s/4, h + s/4) lit from phi_i and seen from phi_r). Dividing by
  ``E · W · sin phi_i · sin phi_r · Δ`` (Δ = s in rad) gives exactly the flatland BRDF of
  docs/conventions.md §3, so a calibrated instrument measures f.
- :class:`MirrorSample` — a flat mirror of width W: the reflected beam (direction
  ``180 − phi_i``) carries ``E · F · W · sin phi_i``, spread by the beam divergence (a Gaussian of
  standard deviation ``beam_divergence_deg``); the detector catches the part inside its window
  ``[phi_r − s/2, phi_r + s/2]``. The peak, at ``phi_i + phi_r = 180``, is the acceptance box
  convolved with the Gaussian; a calibration fits it. With zero divergence it is the profile model
  of a one-facet flat profile (up to the bin's edge convention).
- :class:`LambertianStandard` — a flatland Lambertian reflector of albedo rho: ``f = rho / 2``
  (``∫ f cos θ dθ`` over the half circle is ``rho``), ``P = E · f · W · sin phi_i · sin phi_r · Δ``.

``theta_deg`` (the plane tilt) is accepted and ignored for now: every plane sees the same
cross-section. Geometric blocking of the beam by the arms is the world's business
(:mod:`drivers.sim.world`), not the sample's.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from scipy.special import ndtr

from estimation.forward import visible_measure_at
from estimation.fresnel import fresnel_reflectance
from estimation.profile import Profile


class VirtualSample(Protocol):
    def power(
        self, phi_i_deg, phi_r_deg, theta_deg=90.0, *, irradiance: float, acceptance_deg: float
    ) -> np.ndarray | float:
        """Optical power (W) into the detector."""


def _angles(phi_i_deg, phi_r_deg) -> tuple[np.ndarray, np.ndarray]:
    pi, pr = np.broadcast_arrays(
        np.asarray(phi_i_deg, dtype=float), np.asarray(phi_r_deg, dtype=float)
    )
    return pi, pr


def _result(x: np.ndarray) -> np.ndarray | float:
    return float(x) if np.ndim(x) == 0 else x


class ProfileSample:
    """A sample whose cross-section is ``profile``; ``ior`` the refractive index (None: F = 1)."""

    def __init__(self, profile: Profile, ior: complex | float | None = None) -> None:
        self.profile = profile
        self.ior = ior

    @property
    def width(self) -> float:
        return self.profile.width

    def power(
        self, phi_i_deg, phi_r_deg, theta_deg=90.0, *, irradiance: float, acceptance_deg: float
    ) -> np.ndarray | float:
        pi, pr = _angles(phi_i_deg, phi_r_deg)
        theta_d = np.radians(0.5 * (pi - pr))
        V = visible_measure_at(self.profile, pi, pr, acceptance_deg)
        F = fresnel_reflectance(theta_d, self.ior)
        return _result(irradiance * F * V * np.cos(theta_d))


class MirrorSample:
    """A flat mirror of ``width`` (the profile's length unit) with the beam's divergence (Gaussian
    standard deviation, degrees) and an optional refractive index (None: F = 1)."""

    def __init__(
        self,
        width: float = 1.0,
        beam_divergence_deg: float = 0.3,
        ior: complex | float | None = None,
    ) -> None:
        if not width > 0:
            raise ValueError(f"mirror width must be positive, not {width}")
        if not beam_divergence_deg >= 0:
            raise ValueError(f"beam_divergence_deg must be >= 0, not {beam_divergence_deg}")
        self.width = float(width)
        self.beam_divergence_deg = float(beam_divergence_deg)
        self.ior = ior

    def power(
        self, phi_i_deg, phi_r_deg, theta_deg=90.0, *, irradiance: float, acceptance_deg: float
    ) -> np.ndarray | float:
        pi, pr = _angles(phi_i_deg, phi_r_deg)
        specular = 180.0 - pi
        lo = pr - 0.5 * acceptance_deg - specular
        hi = pr + 0.5 * acceptance_deg - specular
        sigma = self.beam_divergence_deg
        if sigma > 0:
            caught = ndtr(hi / sigma) - ndtr(lo / sigma)
        else:
            caught = ((lo <= 0) & (hi > 0)).astype(float)
        F = fresnel_reflectance(np.radians(pi - 90.0), self.ior)
        total = irradiance * F * self.width * np.sin(np.radians(pi))
        return _result(total * caught)


class LambertianStandard:
    """A flatland Lambertian reflectance standard of albedo ``rho`` and ``width``."""

    def __init__(self, rho: float, width: float = 1.0) -> None:
        if not 0 <= rho <= 1:
            raise ValueError(f"rho must be in [0, 1], not {rho}")
        if not width > 0:
            raise ValueError(f"width must be positive, not {width}")
        self.rho = float(rho)
        self.width = float(width)

    @property
    def brdf(self) -> float:
        """The flatland BRDF f = rho / 2 (1/rad)."""
        return 0.5 * self.rho

    def power(
        self, phi_i_deg, phi_r_deg, theta_deg=90.0, *, irradiance: float, acceptance_deg: float
    ) -> np.ndarray | float:
        pi, pr = _angles(phi_i_deg, phi_r_deg)
        delta = math.radians(acceptance_deg)
        s = np.sin(np.radians(pi)) * np.sin(np.radians(pr))
        return _result(irradiance * self.brdf * self.width * s * delta)
