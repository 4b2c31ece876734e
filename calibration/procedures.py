"""Calibration procedures on an instrument (docs/calibration.md).

An *instrument* has ``.gonio``
(:class:`drivers.base.Goniometer`), ``.lamp`` (:class:`drivers.base.LightSource`), ``.detector``
(:class:`drivers.base.Detector`), a ``.sample_changer`` (:class:`drivers.base.SampleChanger`: the
operator on hardware, the simulator's own on the simulated instrument), ``.name``,
``.acceptance_deg`` (None when unknown) and ``.sleep`` (None: wall time). Every procedure

- moves only through ``gonio.move()`` (soft limits and the arm-separation rule apply; the
  light arm stays on the side of the detector arm it starts on: all default geometries have
  φi < φr);
- places its artefact (the diffuse standard, the mirror) with the sample changer (the sample
  is put back at the end);
- switches the lamp off at the end and on any error;
- returns a :class:`~calibration.records.CalibrationRecord` (not saved: the caller decides).

Procedures: :func:`run_dark`, :func:`run_reference` (Lambertian standard),
:func:`run_direct_beam` (the beam after one reflection on a mirror of known reflectance),
:func:`run_mirror_zero` (arm zero offsets), :func:`run_detector_range` (linearity and ranges).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np

from calibration.fits import (
    RANGES_6485_A,
    current_range,
    fit_light_zero_from_amplitudes,
    fit_linearity,
    fit_mirror_peak,
    fit_proportional,
    fit_zero_sum,
)
from calibration.records import CalibrationRecord
from drivers.base import Artefact, LampStatus, Prompt, Reading, check_lamp
from drivers.errors import DeviceError
from estimation.errors import InputError
from estimation.fresnel import fresnel_reflectance

log = logging.getLogger("calibration")


#: (φi, φr) pairs for the diffuse reference, all with φi < φr − 6° and 40° ≤ φ ≤ 140°: away
#: from grazing, where sin φ is flat, so an arm zero error of δ biases K by only ~cot φ·δ.
DEFAULT_REFERENCE_GEOMETRY: tuple[tuple[float, float], ...] = (
    (40.0, 80.0), (45.0, 135.0), (60.0, 120.0), (50.0, 140.0),
    (70.0, 110.0), (40.0, 140.0), (55.0, 95.0), (80.0, 130.0),
)  # fmt: skip
#: Light-arm angles for the mirror scans (φr = 180 − φi > φi).
DEFAULT_MIRROR_PHI_I: tuple[float, ...] = (20.0, 35.0, 50.0, 65.0, 80.0)
#: Lamp levels (fractions of full scale) for the detector-range run: four decades.
DEFAULT_INTENSITIES: tuple[float, ...] = (
    1.0, 0.7, 0.5, 0.3, 0.2, 0.1, 0.07, 0.05, 0.03, 0.02, 0.01, 0.005, 0.002, 0.001,
)  # fmt: skip


# ---------------------------------------------------------------------------- helpers
def instrument_id(instrument: Any, given: str | None = None) -> str:
    """The id records are filed under: ``given``, else ``instrument.name``."""
    return given or instrument.name or "default"


def acceptance_of(instrument: Any, given: float | None = None) -> float:
    """The detector's angular acceptance s (deg): ``given``, else ``instrument.acceptance_deg``;
    InputError if none is known."""
    v = given if given is not None else instrument.acceptance_deg
    if v is None:
        raise InputError(
            "the detector's angular acceptance is unknown: pass acceptance_deg (degrees)"
        )
    v = float(v)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"acceptance_deg must be a positive number, not {v!r}")
    return v


def _sleep_fn(instrument: Any) -> Callable[[float], None]:
    """How to wait a settle time: ``instrument.sleep`` (the simulated clock), else wall time."""
    return instrument.sleep or time.sleep


@contextmanager
def _safe(instrument: Any) -> Iterator[None]:
    """Lamp off at the end and on any error (an error switching off is logged, not raised over
    the original one); the sample changer puts the sample back."""
    try:
        yield
    finally:
        try:
            instrument.lamp.off()
        except Exception as exc:  # noqa: BLE001 - report, keep the original error
            log.error("calibration: switching the lamp off failed: %s", exc)
        try:
            instrument.sample_changer.restore()
        except Exception as exc:  # noqa: BLE001
            log.error("calibration: putting the sample back failed: %s", exc)


def _place(instrument: Any, artefact: Artefact, prompt: Prompt | None, msg: str) -> None:
    """Put the artefact in the beam through the instrument's sample changer."""
    instrument.sample_changer.place(artefact, msg, prompt)


def _configure(instrument: Any, configure_detector: bool, nplc: float | None) -> None:
    if configure_detector:
        instrument.detector.configure(nplc=nplc, auto_range=True)


def _lamp_up(instrument: Any, intensity: float, timeout_s: float) -> LampStatus:
    instrument.lamp.on(intensity)
    st = instrument.lamp.wait_ready(timeout_s)
    _check_lamp(st, "after warm-up")
    return st


def _check_lamp(st: LampStatus, when: str) -> None:
    check_lamp(st, when)


def _read(instrument: Any, n_average: int, what: str) -> Reading:
    r = instrument.detector.read(n_average)
    if r.overflow or not math.isfinite(r.value):
        raise DeviceError("detector", f"overflow while measuring {what}")
    return r


def _mean_u(r: Reading) -> float:
    """Standard uncertainty of a mean reading."""
    return float(r.std) / math.sqrt(r.n) if r.n > 1 else 0.0


def _dark(instrument: Any, dark: CalibrationRecord | float | None, n_average: int):
    """(dark_A, u_dark_A): from a dark record, a number, or measured now with the lamp off."""
    if isinstance(dark, CalibrationRecord):
        if dark.kind != "dark":
            raise InputError(f"a {dark.kind!r} record was given as the dark calibration")
        return dark.value("dark_A"), dark.uncertainty("dark_A")
    if dark is not None:
        return float(dark), 0.0
    instrument.lamp.off()
    r = _read(instrument, max(n_average, 10), "the dark current")
    return float(r.value), _mean_u(r)


def _move(instrument: Any, phi_i: float, phi_r: float) -> tuple[float, float]:
    got = instrument.gonio.move({"light": float(phi_i), "detector": float(phi_r)})
    return float(got["light"]), float(got["detector"])


def _point(instrument, phi_i, phi_r, n_average, settle, settle_s, what):
    """Move, settle, read the detector and the lamp: (φi, φr, I, u_I, lamp output)."""
    mi, mr = _move(instrument, phi_i, phi_r)
    if settle_s > 0:
        settle(settle_s)
    r = _read(instrument, n_average, what)
    st = instrument.lamp.status()
    _check_lamp(st, f"while measuring {what}")
    return mi, mr, float(r.value), _mean_u(r), float(st.output)


def _zero_errors(zero: CalibrationRecord | None) -> tuple[float, float]:
    """(δ_light, δ_detector) in degrees from a mirror-zero record (0, 0 without one)."""
    if zero is None:
        return 0.0, 0.0
    if zero.kind != "mirror_zero":
        raise InputError(f"a {zero.kind!r} record was given as the mirror-zero calibration")
    return (
        float(zero.values.get("light_zero_error_deg", 0.0)),
        float(zero.values.get("detector_zero_error_deg", 0.0)),
    )


def _new(kind: str, instrument: Any, iid: str | None, values, unc, arrays, notes):
    return CalibrationRecord(
        kind=kind,
        instrument=instrument_id(instrument, iid),
        values=values,
        uncertainties=unc,
        arrays={k: np.asarray(v, dtype=float) for k, v in arrays.items()},
        notes=notes,
    )


# ---------------------------------------------------------------------------- dark
def run_dark(
    instrument: Any,
    n_average: int = 100,
    *,
    configure_detector: bool = True,
    nplc: float | None = None,
    instrument_id: str | None = None,
) -> CalibrationRecord:
    """The dark signal: lamp off, ``n_average`` readings. Values ``dark_A`` (mean, uncertainty
    std/√n) and ``noise_A`` (standard deviation of one reading). The arms are not moved."""
    with _safe(instrument):
        _configure(instrument, configure_detector, nplc)
        instrument.lamp.off()
        st = instrument.lamp.status()
        if st.on:
            raise DeviceError("lamp", "still on after switching off: cannot measure the dark")
        r = _read(instrument, n_average, "the dark current")
    return _new(
        "dark",
        instrument,
        instrument_id,
        {"dark_A": r.value, "noise_A": r.std, "n_average": float(r.n)},
        {"dark_A": _mean_u(r)},
        {},
        "lamp off; detector auto range",
    )


# ---------------------------------------------------------------------------- reference
def run_reference(
    instrument: Any,
    rho: float = 0.99,
    geometry: Sequence[tuple[float, float]] = DEFAULT_REFERENCE_GEOMETRY,
    dark: CalibrationRecord | float | None = None,
    *,
    zero: CalibrationRecord | None = None,
    u_rho: float = 0.0,
    n_average: int = 10,
    acceptance_deg: float | None = None,
    standard_width: float = 1.0,
    lamp_intensity: float = 1.0,
    lamp_timeout_s: float = 120.0,
    settle_s: float = 0.0,
    prompt: Prompt | None = None,
    configure_detector: bool = True,
    nplc: float | None = None,
    instrument_id: str | None = None,
) -> CalibrationRecord:
    """The instrument constant K from a flatland Lambertian standard of albedo ``rho``
    (f = rho/2): at each (φi, φr) of ``geometry``

        I − dark = K · (lamp/lamp_ref) · (rho/2) · sin φi · sin φr · Δ,

    least squares over the points (measured angles), K = R·E·W·lamp_ref with lamp_ref the mean
    lamp output during the run. Uncertainty of K: the fit's (weighted by the readings' errors,
    scaled by the scatter) combined with ``u_rho``/rho. ``dark``: a dark record, a current, or
    None to measure it now. ``zero``: a mirror-zero record whose arm errors are added to the
    measured angles (only needed while they are not yet in the instrument config: an error of
    0.3° at φ = 20° is a 1.4 % error of sin φ, hence of K)."""
    if not 0 < rho <= 1:
        raise InputError(f"rho must be in (0, 1], not {rho!r}")
    geometry = [(float(a), float(b)) for a, b in geometry]
    if len(geometry) < 2:
        raise InputError("reference: at least 2 geometries are needed")
    acc = acceptance_of(instrument, acceptance_deg)
    settle = _sleep_fn(instrument)
    rows = []
    with _safe(instrument):
        _configure(instrument, configure_detector, nplc)
        dark_A, u_dark = _dark(instrument, dark, n_average)

        standard = Artefact("standard", rho=rho, width=standard_width)
        _place(instrument, standard, prompt, f"place the diffuse standard (rho = {rho:g})")
        _lamp_up(instrument, lamp_intensity, lamp_timeout_s)
        for phi_i, phi_r in geometry:
            rows.append(
                _point(instrument, phi_i, phi_r, n_average, settle, settle_s, "the standard")
            )
    pi, pr, sig, u_sig, lamp = (np.array(c) for c in zip(*rows, strict=True))
    d_light, d_det = _zero_errors(zero)
    pi, pr = pi + d_light, pr + d_det
    lamp_ref = float(np.mean(lamp))
    delta = math.radians(acc)
    x = (lamp / lamp_ref) * 0.5 * rho * np.sin(np.radians(pi)) * np.sin(np.radians(pr)) * delta
    y = sig - dark_A
    u_y = np.sqrt(u_sig**2 + u_dark**2)
    fit = fit_proportional(x, y, u_y if np.all(u_y > 0) else None)
    K = fit.K
    u_fit = fit.u_K if math.isfinite(fit.u_K) else 0.0
    u_K = math.hypot(u_fit, K * u_rho / rho)
    u_lamp = float(np.std(lamp, ddof=1) / math.sqrt(lamp.size)) if lamp.size > 1 else 0.0
    rel_rms = float(np.sqrt(np.mean((fit.residuals / y) ** 2)))
    values = {
        "K_A": K,
        "lamp_ref": lamp_ref,
        "acceptance_deg": acc,
        "rho": rho,
        "standard_width": standard_width,
        "dark_A": dark_A,
        "rel_residual_rms": rel_rms,
        "light_zero_error_deg": d_light,
        "detector_zero_error_deg": d_det,
    }
    unc = {"K_A": u_K, "lamp_ref": u_lamp, "rho": u_rho, "dark_A": u_dark}
    arrays = {"phi_i": pi, "phi_r": pr, "signal": sig, "signal_u": u_sig, "lamp_output": lamp}
    notes = (
        "method=lambertian; flatland Lambertian standard f = rho/2; K = R*E*W*lamp_ref "
        "(I - dark = K (lamp/lamp_ref) f sin(phi_i) sin(phi_r) Delta)"
    )
    return _new("reference", instrument, instrument_id, values, unc, arrays, notes)


# ---------------------------------------------------------------------------- mirror scans
def _scan_peak(instrument, phi_i, center, span, step, n_average, settle, settle_s, acc, recenter):
    """Scan the detector arm around ``center`` at light angle ``phi_i``; if the largest reading
    sits at an end of the scan (the peak is outside), move the scan there and repeat (at most
    ``recenter`` times). Returns measured (φi, φr[], I[], u_I[], lamp[])."""
    for attempt in range(recenter + 1):
        targets = center + np.arange(-0.5 * span, 0.5 * span + 1e-9, step)
        pts = [
            _point(instrument, phi_i, float(t), n_average, settle, settle_s, "the mirror")
            for t in targets
        ]
        mi = np.array([p[0] for p in pts])
        mr, sig, u, lamp = (np.array([p[k] for p in pts]) for k in (1, 2, 3, 4))
        k = int(np.argmax(sig))  # only to see whether the peak is inside the scan
        edge = 0.25 * acc + step
        if mr[0] + edge <= mr[k] <= mr[-1] - edge or attempt == recenter:
            return float(np.mean(mi)), mr, sig, u, lamp
        log.info("mirror peak at φi=%.2f near the scan's end (%.2f°): rescanning", phi_i, mr[k])
        center = float(mr[k])
    raise AssertionError("unreachable")


def _mirror_peaks(
    instrument, phi_i_list, span_deg, step_deg, n_average, settle_s, acc, dark_A, sum_guess
):
    settle = _sleep_fn(instrument)
    peaks, scans = [], []
    for phi_i in phi_i_list:
        center = 180.0 - float(phi_i) - sum_guess
        mi, mr, sig, u, lamp = _scan_peak(
            instrument, float(phi_i), center, span_deg, step_deg, n_average, settle, settle_s,
            acc, recenter=3,
        )  # fmt: skip
        fit = fit_mirror_peak(mr, sig, acc, u_signal=u if np.all(u > 0) else None)
        peaks.append((mi, fit, float(np.mean(lamp))))
        scans.append((np.full(mr.size, mi), mr, sig, lamp))
    return peaks, scans


def _scan_size(acc: float, span_deg: float | None, step_deg: float | None) -> tuple[float, float]:
    """The mirror scans' span and step (deg): given, else 3° in 0.1° steps for an acceptance up
    to 1.5°, and for a wider one a span of twice the acceptance in 60 steps, so that the scan
    sees both edges of the acceptance box whatever the plan's grid step is."""
    span = float(span_deg) if span_deg is not None else max(3.0, 2.0 * acc)
    step = float(step_deg) if step_deg is not None else max(0.1, round(span / 60.0, 3))
    return span, step


def _mirror_sample(divergence_deg: float, ior) -> Artefact:
    return Artefact("mirror", width=1.0, beam_divergence_deg=divergence_deg, ior=ior)


def _zero_offset(instrument: Any, axis: str) -> float | None:
    try:
        return float(instrument.gonio.config.axis(axis).zero_offset_deg)
    except KeyError:
        return None


def run_mirror_zero(
    instrument: Any,
    phi_i_list: Sequence[float] = DEFAULT_MIRROR_PHI_I,
    span_deg: float | None = None,
    step_deg: float | None = None,
    *,
    light_zero: str = "home",
    n_average: int = 2,
    ior: complex | float | None = None,
    acceptance_deg: float | None = None,
    lamp_intensity: float = 1.0,
    lamp_timeout_s: float = 120.0,
    settle_s: float = 0.0,
    prompt: Prompt | None = None,
    sim_divergence_deg: float = 0.3,
    configure_detector: bool = True,
    nplc: float | None = None,
    instrument_id: str | None = None,
) -> CalibrationRecord:
    """Arm zero errors from the specular peak of a flat mirror.

    For each light-arm angle φi the detector arm scans ``span_deg`` around 180 − φi in steps of
    ``step_deg`` (default: 3° in 0.1° steps, wider for an acceptance over 1.5°: ``_scan_size``);
    each scan is FITTED with the acceptance box ⊗ Gaussian beam (centre c,
    amplitude, σ, baseline). The true specular condition φi_true + φr_true = 180 gives, with
    true = driver + δ, the SUM Σ = δ_light + δ_detector = 180 − φi − c only. ``light_zero``
    says where the split comes from:

    - ``"home"``: the light arm's configured zero is taken as right (δ_light = 0, from its
      mechanical home); δ_detector = Σ;
    - ``"amplitude"``: δ_light from the peak heights, A ∝ F·sin(φi + δ_light) (an overfilled flat
      mirror intercepts E·W·sin φi_true); δ_detector = Σ − δ_light.

    A wedge ε of the mirror (normal at 90° + ε) shifts Σ by −2ε and δ_light by −ε; it cannot be
    told from the arms' errors with one mirror orientation (docs/calibration.md §4).
    Values (deg): ``sum_error_deg``, ``light_zero_error_deg``, ``detector_zero_error_deg``,
    ``sum_slope`` (deg/deg; ≠ 0 means an arm's scale is off), ``beam_sigma_deg``, and when the
    goniometer exposes its config the corrected ``light_zero_offset_deg`` /
    ``detector_zero_offset_deg`` (configured + δ) to put into the instrument config."""
    if light_zero not in ("home", "amplitude"):
        raise InputError(f"light_zero must be 'home' or 'amplitude', not {light_zero!r}")
    phi_i_list = [float(p) for p in phi_i_list]
    if not phi_i_list:
        raise InputError("mirror zero: phi_i_list is empty")
    if light_zero == "amplitude" and len(phi_i_list) < 3:
        raise InputError("mirror zero: light_zero='amplitude' needs at least 3 light angles")
    span_deg, step_deg = _scan_size(acceptance_of(instrument, acceptance_deg), span_deg, step_deg)
    if not (span_deg > 0 and 0 < step_deg <= span_deg / 6):
        raise InputError("mirror zero: need span_deg > 0 and at most span/6 for step_deg")
    acc = acceptance_of(instrument, acceptance_deg)
    with _safe(instrument):
        _configure(instrument, configure_detector, nplc)
        dark_A, _ = _dark(instrument, None, 10)
        _place(instrument, _mirror_sample(sim_divergence_deg, ior), prompt, "place the flat mirror")
        _lamp_up(instrument, lamp_intensity, lamp_timeout_s)
        peaks, scans = _mirror_peaks(
            instrument, phi_i_list, span_deg, step_deg, n_average, settle_s, acc, dark_A, 0.0
        )
    mi = np.array([p[0] for p in peaks])
    fits = [p[1] for p in peaks]
    lamp = np.array([p[2] for p in peaks])
    centers = np.array([f.center for f in fits])
    u_centers = np.array([f.u_center for f in fits])
    amps = np.array([f.amplitude for f in fits])
    u_amps = np.array([f.u_amplitude for f in fits])
    zs = fit_zero_sum(mi, centers, u_centers)
    values: dict[str, float] = {
        "sum_error_deg": zs.sum_error,
        "sum_slope": zs.slope,
        "beam_sigma_deg": float(np.mean([f.sigma for f in fits])),
        "acceptance_deg": acc,
    }
    unc: dict[str, float] = {"sum_error_deg": zs.u_sum_error, "sum_slope": zs.u_slope}
    if light_zero == "amplitude":
        norm = amps * (lamp.mean() / lamp)
        F = fresnel_reflectance(np.radians(mi - 90.0), ior)
        af = fit_light_zero_from_amplitudes(mi, norm, u_amps * (lamp.mean() / lamp), F=F)
        d_light, u_light = af.light_error, af.u_light_error
        values["amplitude_C_A"] = af.C
        unc["amplitude_C_A"] = af.u_C
    else:
        d_light, u_light = 0.0, 0.0
    values["light_zero_error_deg"] = d_light
    unc["light_zero_error_deg"] = u_light
    values["detector_zero_error_deg"] = zs.sum_error - d_light
    unc["detector_zero_error_deg"] = math.hypot(zs.u_sum_error, u_light)
    for axis, delta in (("light", d_light), ("detector", zs.sum_error - d_light)):
        z = _zero_offset(instrument, axis)
        if z is not None:
            values[f"{axis}_zero_offset_deg"] = z + delta
            unc[f"{axis}_zero_offset_deg"] = unc[f"{axis}_zero_error_deg"]
    s_pi, s_pr, s_sig, s_lamp = (np.concatenate(c) for c in zip(*scans, strict=True))
    arrays = {
        "peak_phi_i": mi,
        "peak_center": centers,
        "peak_center_u": u_centers,
        "peak_amplitude": amps,
        "peak_amplitude_u": u_amps,
        "peak_sigma": [f.sigma for f in fits],
        "peak_lamp_output": lamp,
        "scan_phi_i": s_pi,
        "scan_phi_r": s_pr,
        "scan_signal": s_sig,
        "scan_lamp_output": s_lamp,
    }
    notes = (
        f"light_zero={light_zero}; true angle = driver angle + zero error; a flat mirror fixes "
        "only the sum of the two arms' errors (minus twice the mirror's wedge); "
        + (
            "the light arm's zero is taken from its mechanical home (error 0)"
            if light_zero == "home"
            else "the light arm's error is fitted from the peak heights A ∝ sin(phi_i + d)"
        )
    )
    return _new("mirror_zero", instrument, instrument_id, values, unc, arrays, notes)


# ---------------------------------------------------------------------------- direct beam
def run_direct_beam(
    instrument: Any,
    mirror_reflectance: float = 1.0,
    phi_i_list: Sequence[float] = (30.0, 45.0, 60.0),
    span_deg: float | None = None,
    step_deg: float | None = None,
    *,
    zero: CalibrationRecord | None = None,
    u_mirror_reflectance: float = 0.0,
    n_average: int = 2,
    acceptance_deg: float | None = None,
    lamp_intensity: float = 1.0,
    lamp_timeout_s: float = 120.0,
    settle_s: float = 0.0,
    prompt: Prompt | None = None,
    sim_divergence_deg: float = 0.3,
    configure_detector: bool = True,
    nplc: float | None = None,
    instrument_id: str | None = None,
) -> CalibrationRecord:
    """The instrument constant K from the beam itself, seen after one reflection.

    Both arms live over the sample (0 < φ < 180), so the detector can never face the light arm
    directly. A flat mirror of known reflectance ``mirror_reflectance`` (F, taken constant over
    the angles used) sends the whole beam that falls on it — E·W·sin φi_true — into the detector
    arm's scan; the fitted peak amplitude (the whole beam inside the window, independent of the
    acceptance) is A = R·E·W·F·sin φi_true·lamp, so K = A·(lamp_ref/lamp)/(F·sin φi_true): the
    same K = R·E·W·lamp_ref as the Lambertian reference (W: the mirror's width, which must be
    the sample's). φi_true = φi + δ_light from ``zero`` (a mirror-zero record) if given.
    Returns a ``reference`` record (notes: method=direct_beam)."""
    if not 0 < mirror_reflectance <= 1:
        raise InputError(f"mirror_reflectance must be in (0, 1], not {mirror_reflectance!r}")
    acc = acceptance_of(instrument, acceptance_deg)
    span_deg, step_deg = _scan_size(acc, span_deg, step_deg)
    d_light, d_det = _zero_errors(zero)
    d_sum = d_light + d_det
    with _safe(instrument):
        _configure(instrument, configure_detector, nplc)
        dark_A, u_dark = _dark(instrument, None, 10)
        _place(
            instrument, _mirror_sample(sim_divergence_deg, None), prompt,
            f"place the reference mirror (reflectance {mirror_reflectance:g})",
        )  # fmt: skip
        _lamp_up(instrument, lamp_intensity, lamp_timeout_s)
        peaks, _scans = _mirror_peaks(
            instrument, phi_i_list, span_deg, step_deg, n_average, settle_s, acc, dark_A, d_sum
        )
    mi = np.array([p[0] for p in peaks])
    lamp = np.array([p[2] for p in peaks])
    amps = np.array([p[1].amplitude for p in peaks])
    u_amps = np.array([p[1].u_amplitude for p in peaks])
    lamp_ref = float(np.mean(lamp))
    s = np.sin(np.radians(mi + d_light))
    k = amps * (lamp_ref / lamp) / (mirror_reflectance * s)
    u_k = u_amps * (lamp_ref / lamp) / (mirror_reflectance * s)
    K = float(np.mean(k))
    u_stat = float(np.std(k, ddof=1) / math.sqrt(k.size)) if k.size > 1 else float(u_k[0])
    u_stat = max(u_stat, float(np.sqrt(np.sum(u_k**2))) / k.size)
    u_K = math.hypot(u_stat, K * u_mirror_reflectance / mirror_reflectance)
    values = {
        "K_A": K,
        "lamp_ref": lamp_ref,
        "acceptance_deg": acc,
        "standard_width": 1.0,
        "mirror_reflectance": mirror_reflectance,
        "dark_A": dark_A,
        "light_zero_error_deg": d_light,
    }
    unc = {"K_A": u_K, "mirror_reflectance": u_mirror_reflectance, "dark_A": u_dark}
    arrays = {"peak_phi_i": mi, "peak_amplitude": amps, "peak_amplitude_u": u_amps,
              "peak_lamp_output": lamp, "K_each": k}  # fmt: skip
    notes = (
        "method=direct_beam; the beam after one reflection on a flat mirror of known "
        "reflectance (the arms cannot face each other); K = A (lamp_ref/lamp) / (F sin phi_i)"
    )
    return _new("reference", instrument, instrument_id, values, unc, arrays, notes)


# ---------------------------------------------------------------------------- detector range
def run_detector_range(
    instrument: Any,
    rho: float = 0.99,
    geometry: tuple[float, float] = (60.0, 120.0),
    intensities: Sequence[float] = DEFAULT_INTENSITIES,
    dark: CalibrationRecord | float | None = None,
    *,
    n_average: int = 10,
    ranges_A: Sequence[float] = RANGES_6485_A,
    lamp_timeout_s: float = 120.0,
    settle_s: float = 0.0,
    prompt: Prompt | None = None,
    configure_detector: bool = True,
    nplc: float | None = None,
    instrument_id: str | None = None,
) -> CalibrationRecord:
    """Linearity and range-to-range gain of the detector: the diffuse standard at one geometry,
    the lamp stepped through ``intensities`` (fractions of full scale, taken as exact: the lamp
    controller regulates its output to the set point — the monitored output is recorded too),
    the meter on auto range. The range of each reading is the one an auto-ranging meter picks
    for that current (``ranges_A``, the 6485's decades by default). Fits: y = S·x·(1 + β·x)
    over all points (β: the nonlinearity, relative response change per unit of lamp level) and
    per range a slope through zero, reported as the ratio to the range of the largest signal.

    Values: ``sensitivity_A`` (S), ``nonlinearity_beta``, ``max_rel_residual`` (of the best line
    through zero), ``reference_range_A``, ``gain_ratio_<range>`` per range;
    arrays: the levels, readings, their ranges and the monitored lamp output."""
    levels = [float(v) for v in intensities]
    if len(levels) < 3 or not all(0 < v <= 1 for v in levels):
        raise InputError("detector range: at least 3 intensities in (0, 1] are needed")
    settle = _sleep_fn(instrument)
    rows = []
    with _safe(instrument):
        _configure(instrument, configure_detector, nplc)
        dark_A, u_dark = _dark(instrument, dark, n_average)

        standard = Artefact("standard", rho=rho)
        _place(instrument, standard, prompt, f"place the diffuse standard (rho = {rho:g})")
        _lamp_up(instrument, max(levels), lamp_timeout_s)
        _move(instrument, *geometry)
        for level in sorted(levels, reverse=True):
            instrument.lamp.on(level)
            _check_lamp(instrument.lamp.status(), f"at lamp level {level:g}")
            if settle_s > 0:
                settle(settle_s)
            r = _read(instrument, n_average, f"the standard at lamp level {level:g}")
            st = instrument.lamp.status()
            _check_lamp(st, f"at lamp level {level:g}")
            rows.append((level, float(r.value), _mean_u(r), float(st.output)))
    x, sig, u_sig, mon = (np.array(c) for c in zip(*rows, strict=True))
    y = sig - dark_A
    u_y = np.sqrt(u_sig**2 + u_dark**2)
    rng = current_range(sig, ranges_A)
    lin = fit_linearity(x, y, u_y, rng)
    values: dict[str, float] = {
        "sensitivity_A": lin.S,
        "nonlinearity_beta": lin.beta,
        "max_rel_residual": lin.max_rel_residual,
        "reference_range_A": lin.reference_range_A,
        "dark_A": dark_A,
    }
    unc: dict[str, float] = {"sensitivity_A": lin.u_S, "nonlinearity_beta": lin.u_beta}
    for r_, (ratio, u_ratio) in sorted(lin.gain_ratios.items()):
        key = f"gain_ratio_{r_:.0e}A"
        values[key] = ratio
        unc[key] = u_ratio
    arrays = {"intensity": x, "signal": sig, "signal_u": u_sig, "range_A": rng,
              "lamp_output": mon}  # fmt: skip
    notes = (
        f"diffuse standard rho={rho:g} at phi_i={geometry[0]:g}, phi_r={geometry[1]:g}; lamp set "
        "point taken as the exact level; ranges inferred from the auto-ranged reading"
    )
    return _new("detector_range", instrument, instrument_id, values, unc, arrays, notes)


def describe(rec: CalibrationRecord) -> str:
    """A few lines for the terminal: kind, instrument, time, values ± uncertainties."""
    head = f"{rec.kind} calibration of {rec.instrument} at {rec.created}"
    return "\n".join([head, *("  " + line for line in rec.summary())])
