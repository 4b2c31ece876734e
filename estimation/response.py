"""The instrument's angular response: what a measured slice is, seen through the source's
divergence and the detector's aperture (docs/rough-regime.md §8).

A goniometer does not sample f(φi, φr) at a point: the source sends a cone of directions about
φi (divergence, a Gaussian of standard deviation σs) and the detector gathers a cone about φr
(its aperture, a disc seen edge-on: in the plane, a box of full width a). For the in-plane
slice at fixed φi, a source direction tilted by δ moves the mirror direction by δ, so to first
order both act along φr: the reading is

    y(φi, φr) = ∫ f(φi, φr − u) k(u) du,      k = box(a) ⊛ N(0, σs),      ∫ k = 1,

a convolution along each incidence's sweep that keeps the row's flux and widens a peak by
Var k = a²/12 + σs². A peak narrower than the grid step (a near-specular core) is then lower
and wider in the data than in the surface's BRDF; fitting the BRDF without k asks the structure
for facets that spread it, and the lobe's figure blames the estimate for the instrument.

On the estimator's grid of step Δ the kernel is the weights ``w[m]``, m = −M..M cells, of
k integrated over each cell: :func:`response_weights`. :func:`apply_response` applies them to
every row in a fixed order of shifted sums (no BLAS: the same bytes on every machine).

``microbrdf estimate --aperture-deg A --divergence-deg S`` gives the kernel of foreign data;
our own sessions' V grid already integrates the detector's acceptance over each cell (the grid
convention), so for them the aperture is the step and nothing more is applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from estimation import budget as work

#: the kernel is cut where its tails hold less than this share of the weight
TAIL = 1e-9


@dataclass(frozen=True)
class Response:
    """An angular response: detector aperture (full width, deg) and source divergence
    (standard deviation, deg). The identity when both are 0."""

    aperture_deg: float = 0.0
    divergence_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("aperture_deg", "divergence_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 20.0):
                raise ValueError(f"{name} must be in [0, 20] deg, not {v!r}")

    @property
    def identity(self) -> bool:
        return self.aperture_deg == 0.0 and self.divergence_deg == 0.0

    @property
    def variance_deg2(self) -> float:
        """Var k = a²/12 + σs² (deg²): how much the response widens a peak."""
        return self.aperture_deg**2 / 12.0 + self.divergence_deg**2

    def as_dict(self) -> dict:
        return {
            "aperture_deg": self.aperture_deg,
            "divergence_deg": self.divergence_deg,
            "rms_width_deg": math.sqrt(self.variance_deg2),
        }


def _cdf(u: np.ndarray, a: float, s: float) -> np.ndarray:
    """The distribution function of k = box(a) ⊛ N(0, s) at u (deg)."""
    if s == 0.0:
        if a == 0.0:
            return (u >= 0).astype(float)
        return np.clip((u + 0.5 * a) / a, 0.0, 1.0)
    if a == 0.0:
        return 0.5 * (1.0 + erf(u / (math.sqrt(2.0) * s)))

    # ∫ of the normal CDF: G(x) = x Φ(x/s) + s φ(x/s); CDF = (G(u + a/2) − G(u − a/2)) / a
    def G(x):
        z = x / s
        return x * 0.5 * (1.0 + erf(z / math.sqrt(2.0))) + s * np.exp(-0.5 * z * z) / math.sqrt(
            2.0 * math.pi
        )

    return (G(u + 0.5 * a) - G(u - 0.5 * a)) / a


def response_weights(response: Response, step_deg: float) -> np.ndarray:
    """The kernel on a grid of step ``step_deg``: weights w[m] for offsets m = −M..M cells (the
    share of k inside [mΔ − Δ/2, mΔ + Δ/2]), symmetric, summing to 1, cut where the tails hold
    less than :data:`TAIL`. ``[1.0]`` for the identity."""
    if response.identity:
        return np.ones(1)
    a, s, d = response.aperture_deg, response.divergence_deg, float(step_deg)
    reach = 0.5 * a + 8.0 * s + d
    m_max = int(math.ceil(reach / d))
    m = np.arange(-m_max, m_max + 1, dtype=float)
    w = _cdf((m + 0.5) * d, a, s) - _cdf((m - 0.5) * d, a, s)
    w = 0.5 * (w + w[::-1])  # exactly symmetric
    keep = np.flatnonzero(w > TAIL * w.max())
    half = int(max(abs(m[keep[0]]), abs(m[keep[-1]])))
    w = w[m_max - half : m_max + half + 1]
    return w / w.sum()


def apply_response(A: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Each row of ``A`` (incidence φi, along φr) convolved with ``weights`` (centred; what the
    kernel sends beyond the grid's ends is lost, as light outside the sweep is). Shifted sums
    in a fixed order: the same bytes on every machine. Its work is charged to the active
    budget (estimation.budget.RESPONSE_TAP_UNITS a cell and tap)."""
    w = np.asarray(weights, dtype=float)
    if w.size == 1:
        return A * w[0]
    work.charge(work.RESPONSE_TAP_UNITS * A.size * w.size)
    half = w.size // 2
    out = np.zeros_like(A, dtype=float)
    n = A.shape[-1]
    for k in range(w.size):
        m = k - half  # out[j] += w[m] · A[j − m]
        if m >= 0:
            out[..., m:] += w[k] * A[..., : n - m]
        else:
            out[..., : n + m] += w[k] * A[..., -m:]
    return out
