"""Fresnel reflectance of a smooth interface, air (n = 1) to a medium of index n.

Unpolarised: F = (|r_s|² + |r_p|²) / 2 with
    r_s = (cos θ − n cos θ_t) / (cos θ + n cos θ_t),
    r_p = (n cos θ − cos θ_t) / (n cos θ + cos θ_t),
    n cos θ_t = sqrt(n² − sin² θ)  (principal branch: the transmitted wave decays in a metal).
A real n is a dielectric; a complex n = n' + i·k a metal (either sign of k gives the same F).
"""

from __future__ import annotations

import numpy as np


def fresnel_reflectance(theta_rad, n: complex | float | None):
    """Unpolarised Fresnel reflectance at incidence angle ``theta_rad`` (radians from the facet
    normal, array-like) for refractive index ``n``; ``n is None`` means an ideal mirror, F = 1."""
    theta = np.asarray(theta_rad, dtype=float)
    if n is None:
        return np.ones_like(theta)
    n = complex(n)
    if n.imag < 0:
        n = n.conjugate()
    cos_i = np.abs(np.cos(theta))
    sin2 = np.sin(theta) ** 2
    n_cos_t = np.sqrt(n * n - sin2 + 0j)  # n · cos θ_t
    cos_t = n_cos_t / n
    rs = (cos_i - n_cos_t) / (cos_i + n_cos_t)
    rp = (n * cos_i - cos_t) / (n * cos_i + cos_t)
    return 0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2)


def parse_index(text: str | None) -> complex | float | None:
    """Read a refractive index from the command line: ``1.5``, ``0.18+3.4j`` (a metal; ``i``
    works too), or ``none``. Raises ValueError for anything else, including NaN, infinite or
    non-positive real parts."""
    if text is None or str(text).strip().lower() in ("", "none", "mirror"):
        return None
    t = str(text).strip().replace("i", "j").replace(" ", "")
    if not t.isascii():
        raise ValueError(f"not a refractive index: {text!r}")
    value = complex(t)
    if not (np.isfinite(value.real) and np.isfinite(value.imag)) or value.real <= 0:
        raise ValueError(f"not a refractive index: {text!r}")
    if value.imag == 0:
        return value.real
    return value
