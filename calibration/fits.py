"""The fits behind the calibrations, as pure functions on arrays (docs/calibration.md).

- :func:`fit_proportional` — least squares y = K·x through zero, with its uncertainty;
- :func:`mirror_peak` / :func:`fit_mirror_peak` — a mirror's specular peak seen by the detector
  arm: the acceptance box (width s) convolved with the beam's Gaussian divergence (σ),
  ``b + A·[Φ((φr − c + s/2)/σ) − Φ((φr − c − s/2)/σ)]``, fitted with ``scipy.optimize.curve_fit``;
- :func:`fit_zero_sum` — the sum of the two arms' zero errors from the peak centres;
- :func:`fit_light_zero_from_amplitudes` — the light arm's zero error from the peak heights
  ``A ∝ sin(φi + δi)`` (an overfilled flat mirror);
- :func:`current_range` / :func:`fit_linearity` — detector ranges and linearity.

Angles in degrees, currents in amperes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import curve_fit
from scipy.special import ndtr

from estimation.errors import InputError

#: Keithley 6485 current ranges (A): 2 nA … 20 mA in decades.
RANGES_6485_A = tuple(2.0 * 10.0**k for k in range(-9, -1))
#: A reading up to this factor above a range's full scale stays on that range.
OVERRANGE = 1.05


def _std_err(residuals: np.ndarray, dof: int) -> float:
    return math.sqrt(float(np.sum(residuals**2)) / dof) if dof > 0 else math.nan


# ---------------------------------------------------------------------------- proportional
@dataclass(frozen=True)
class ProportionalFit:
    """y = K·x: the slope, its standard uncertainty, the residuals and the reduced chi²
    (NaN when no per-point uncertainties were given)."""

    K: float
    u_K: float
    residuals: np.ndarray
    chi2_reduced: float


def fit_proportional(x, y, u_y=None) -> ProportionalFit:
    """Weighted least squares of y = K·x. With ``u_y`` (all > 0) the weights are 1/u_y² and the
    uncertainty is scaled up by √χ²_red when the scatter is larger than ``u_y`` says (Birge
    ratio, never scaled down); without, the uncertainty comes from the residual scatter."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size < 1 or x.size != y.size:
        raise InputError("proportional fit: x and y must be non-empty and of equal length")
    n = x.size
    weighted = u_y is not None and np.all(np.asarray(u_y, dtype=float) > 0)
    w = 1.0 / np.asarray(u_y, dtype=float).ravel() ** 2 if weighted else np.ones(n)
    sxx = float(np.sum(w * x * x))
    if not sxx > 0:
        raise InputError("proportional fit: all x are zero")
    K = float(np.sum(w * x * y)) / sxx
    r = y - K * x
    if weighted:
        chi2 = float(np.sum(w * r * r)) / (n - 1) if n > 1 else math.nan
        u = math.sqrt(1.0 / sxx) * (max(1.0, math.sqrt(chi2)) if n > 1 else 1.0)
    else:
        chi2 = math.nan
        u = _std_err(r, n - 1) / math.sqrt(sxx) if n > 1 else math.nan
    return ProportionalFit(K, u, r, chi2)


# ---------------------------------------------------------------------------- mirror peak
def mirror_peak(phi_r, amplitude, center, sigma, baseline, acceptance_deg):
    """Signal of the detector at ``phi_r`` (deg) for a specular beam centred at ``center``:
    the fraction of a Gaussian beam (std ``sigma``) inside the window [φr − s/2, φr + s/2]."""
    phi_r = np.asarray(phi_r, dtype=float)
    half = 0.5 * acceptance_deg
    s = max(float(sigma), 1e-9)
    caught = ndtr((phi_r + half - center) / s) - ndtr((phi_r - half - center) / s)
    return baseline + amplitude * caught


@dataclass(frozen=True)
class PeakFit:
    """A fitted mirror peak: amplitude A (A, the whole beam inside the window), centre c (deg,
    in the detector arm's angle), beam σ (deg), baseline (A), their standard uncertainties,
    and the residual RMS (A)."""

    amplitude: float
    center: float
    sigma: float
    baseline: float
    u_amplitude: float
    u_center: float
    u_sigma: float
    u_baseline: float
    residual_rms: float


def fit_mirror_peak(
    phi_r, signal, acceptance_deg: float, u_signal=None, baseline: float | None = None
) -> PeakFit:
    """Fit :func:`mirror_peak` to one detector-arm scan (``scipy.optimize.curve_fit``).

    ``baseline``: fix the baseline (e.g. the dark current) instead of fitting it. The starting
    point is the signal-weighted centroid and the scan's extremes (no argmax is used as the
    answer). InputError when the scan holds no peak or the fit does not converge."""
    x = np.asarray(phi_r, dtype=float).ravel()
    y = np.asarray(signal, dtype=float).ravel()
    order = np.argsort(x)
    x, y = x[order], y[order]
    s = float(acceptance_deg)
    npar = 3 if baseline is not None else 4
    if x.size < npar + 2:
        raise InputError(f"mirror peak fit: {x.size} points are too few")
    lo = float(np.min(y)) if baseline is None else float(baseline)
    height = float(np.max(y)) - lo
    if not height > 0:
        raise InputError("mirror peak fit: the scan shows no peak (flat signal)")
    w = np.clip(y - lo, 0.0, None)
    c0 = float(np.sum(w * x) / np.sum(w))
    span = float(x[-1] - x[0])
    step = span / max(x.size - 1, 1)
    sig0 = max(0.25 * s, step)
    # the plateau of box ⊗ Gaussian is A·erf(s / (2√2 σ)); start A from the peak height
    a0 = height / max(math.erf(s / (2.0 * math.sqrt(2.0) * sig0)), 1e-3)
    # fit in normalised units (signal relative to the peak height, angle relative to c0):
    # the parameters are then all of order 1 and the optimiser converges to machine precision
    xs = x - c0
    ys = (y - lo) / height
    sigma_w = None
    if u_signal is not None:
        u = np.asarray(u_signal, dtype=float).ravel()[order]
        if np.all(u > 0):
            sigma_w = u / height
    lo_x, hi_x = xs[0] - s, xs[-1] + s
    sig_hi = max(span, s) * 2
    if baseline is None:

        def model(p, a, c, sg, b):
            return mirror_peak(p, a, c, sg, b, s)

        p0 = [a0 / height, 0.0, sig0, 0.0]
        bounds = ([0.0, lo_x, 1e-4, -np.inf], [np.inf, hi_x, sig_hi, np.inf])
    else:

        def model(p, a, c, sg):
            return mirror_peak(p, a, c, sg, 0.0, s)

        p0 = [a0 / height, 0.0, sig0]
        bounds = ([0.0, lo_x, 1e-4], [np.inf, hi_x, sig_hi])
    try:
        popt, pcov = curve_fit(
            model, xs, ys, p0=p0, sigma=sigma_w, absolute_sigma=sigma_w is not None,
            bounds=bounds, max_nfev=5000, ftol=1e-14, xtol=1e-14, gtol=1e-14,
        )  # fmt: skip
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"mirror peak fit did not converge ({exc})") from None
    perr = np.sqrt(np.clip(np.diag(pcov), 0.0, None)) if np.all(np.isfinite(pcov)) else None
    if perr is None:
        perr = np.full(len(popt), math.nan)
    resid = (ys - model(xs, *popt)) * height
    rms = float(np.sqrt(np.mean(resid**2)))
    a, c, sg = popt[0] * height, popt[1] + c0, popt[2]
    ua, uc, usg = perr[0] * height, perr[1], perr[2]
    if baseline is None:
        b, ub = lo + popt[3] * height, perr[3] * height
    else:
        b, ub = float(baseline), 0.0
    return PeakFit(float(a), float(c), float(sg), float(b), float(ua), float(uc), float(usg),
                   float(ub), rms)  # fmt: skip


# ---------------------------------------------------------------------------- arm zeros
@dataclass(frozen=True)
class ZeroSumFit:
    """Σ = δ_light + δ_detector (deg; true angle = driver angle + δ), its uncertainty, and the
    slope of φi + c − 180 against φi (deg per deg; nonzero means an arm's scale is wrong)."""

    sum_error: float
    u_sum_error: float
    slope: float
    u_slope: float


def fit_zero_sum(phi_i, center, u_center=None) -> ZeroSumFit:
    """From peak centres ``center`` (detector-arm angle, deg) at light-arm angles ``phi_i``:
    the true specular condition φi_true + φr_true = 180 gives φi + c + Σ = 180 for each peak,
    so Σ = 180 − φi − c; weighted mean over the peaks, uncertainty from the stated errors or
    the scatter, whichever is larger."""
    pi = np.asarray(phi_i, dtype=float).ravel()
    c = np.asarray(center, dtype=float).ravel()
    s = 180.0 - pi - c
    n = s.size
    if n == 0:
        raise InputError("zero-offset fit: no peaks")
    u = None if u_center is None else np.asarray(u_center, dtype=float).ravel()
    if u is not None and np.all(np.isfinite(u)) and np.all(u > 0):
        w = 1.0 / u**2
    else:
        w = np.ones(n)
        u = None
    mean = float(np.sum(w * s) / np.sum(w))
    u_stat = math.sqrt(1.0 / float(np.sum(w))) if u is not None else 0.0
    u_scatter = _std_err(s - mean, n - 1) / math.sqrt(n) if n > 1 else math.nan
    u_sum = max(u_stat, u_scatter) if n > 1 else u_stat
    slope, u_slope = math.nan, math.nan
    if n > 2 and np.ptp(pi) > 0:
        A = np.vstack([np.ones(n), pi - pi.mean()]).T
        coef, *_ = np.linalg.lstsq(A * np.sqrt(w)[:, None], s * np.sqrt(w), rcond=None)
        r = s - A @ coef
        sxx = float(np.sum(w * (pi - pi.mean()) ** 2))
        chi = _std_err(r * np.sqrt(w), n - 2)
        slope = float(-coef[1])  # of φi + c − 180 = −Σ(φi)
        u_slope = chi / math.sqrt(sxx)
    return ZeroSumFit(mean, u_sum, slope, u_slope)


@dataclass(frozen=True)
class AmplitudeFit:
    """A = C·F(φi)·sin(φi + δi): C (A, at the lamp output the amplitudes were normalised to),
    the light arm's zero error δi (deg), their uncertainties and correlation."""

    C: float
    light_error: float
    u_C: float
    u_light_error: float
    correlation: float


def fit_light_zero_from_amplitudes(phi_i, amplitude, u_amplitude=None, F=None) -> AmplitudeFit:
    """The light arm's zero error from the heights of the mirror peaks: an overfilled flat
    mirror intercepts E·W·sin(φi_true), so A_k = C·F_k·sin(φi_k + δi). Needs ≥ 3 peaks over a
    good spread of φi (the leverage is cot φi: low angles count most). ``F``: the mirror's
    reflectance at each peak (None: constant)."""
    pi = np.asarray(phi_i, dtype=float).ravel()
    a = np.asarray(amplitude, dtype=float).ravel()
    if pi.size < 3:
        raise InputError("light zero from amplitudes: at least 3 peaks are needed")
    Fk = np.ones_like(pi) if F is None else np.asarray(F, dtype=float).ravel()
    target = a / Fk
    u = None
    if u_amplitude is not None:
        uu = np.asarray(u_amplitude, dtype=float).ravel() / Fk
        if np.all(np.isfinite(uu)) and np.all(uu > 0):
            u = uu

    def model(p, C, d):
        return C * np.sin(np.radians(p + d))

    C0 = float(np.mean(target / np.sin(np.radians(pi))))
    try:
        popt, pcov = curve_fit(model, pi, target, p0=[C0, 0.0], sigma=u, absolute_sigma=False)
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"light zero from amplitudes did not converge ({exc})") from None
    if not np.all(np.isfinite(pcov)):
        pcov = np.full((2, 2), math.nan)
    uc, ud = np.sqrt(np.clip(np.diag(pcov), 0, None))
    corr = float(pcov[0, 1] / (uc * ud)) if uc > 0 and ud > 0 else math.nan
    return AmplitudeFit(float(popt[0]), float(popt[1]), float(uc), float(ud), corr)


# ---------------------------------------------------------------------------- detector range
def current_range(current_A, ranges_A=RANGES_6485_A) -> np.ndarray:
    """The range an auto-ranging meter uses for each current: the smallest full scale r with
    |I| ≤ 1.05·r (the top range beyond)."""
    cur = np.abs(np.asarray(current_A, dtype=float))
    r = np.asarray(sorted(ranges_A), dtype=float)
    idx = np.searchsorted(r * OVERRANGE, cur, side="left")
    return r[np.clip(idx, 0, r.size - 1)]


@dataclass(frozen=True)
class LinearityFit:
    """Detector response y = S·x·(1 + β·x) over all points, and per range the slope ratio to
    the reference range (the range of the largest signal)."""

    S: float
    u_S: float
    beta: float
    u_beta: float
    max_rel_residual: float
    reference_range_A: float
    gain_ratios: dict[float, tuple[float, float]]  # range → (ratio, uncertainty)


def fit_linearity(x, y, u_y, range_A) -> LinearityFit:
    """``x``: the lamp level (fraction); ``y``: net detector current (A), ``u_y`` its standard
    uncertainty; ``range_A``: the range of each reading. Relative weights (1/u_y²)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    u = np.asarray(u_y, dtype=float).ravel()
    rng = np.asarray(range_A, dtype=float).ravel()
    if x.size < 3:
        raise InputError("linearity fit: at least 3 levels are needed")
    # Guard against zero stated noise (a quiet emulator): a floor of 1e-7 of each reading.
    u = np.maximum(u, 1e-7 * np.abs(y) + 1e-30)
    w = 1.0 / u**2
    A = np.vstack([x, x * x]).T
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
    r = y - A @ coef
    cov = np.linalg.inv((A * w[:, None]).T @ A)
    chi2 = float(np.sum(w * r * r)) / max(x.size - 2, 1)
    cov *= max(1.0, chi2)
    S, q = float(coef[0]), float(coef[1])
    beta = q / S
    u_S = math.sqrt(cov[0, 0])
    var_beta = cov[1, 1] / S**2 + q * q * cov[0, 0] / S**4 - 2 * q * cov[0, 1] / S**3
    u_beta = math.sqrt(max(var_beta, 0.0))
    lin = fit_proportional(x, y, u)
    max_rel = float(np.max(np.abs(lin.residuals / y)))
    ref = float(rng[np.argmax(np.abs(y))])
    slopes = {}
    for r_ in np.unique(rng):
        m = rng == r_
        slopes[float(r_)] = fit_proportional(x[m], y[m], u[m])
    ref_fit = slopes[ref]
    ratios = {}
    for r_, ft in slopes.items():
        ratio = ft.K / ref_fit.K
        if r_ == ref:
            ratios[r_] = (1.0, 0.0)
        else:
            ratios[r_] = (ratio, abs(ratio) * math.hypot(ft.u_K / ft.K, ref_fit.u_K / ref_fit.K))
    return LinearityFit(S, u_S, beta, u_beta, max_rel, ref, ratios)
