"""Detector signal → flatland BRDF f → visible measure V (docs/calibration.md §2).

The simulated and the real instrument follow the same flatland model (docs/forward-model.md,
drivers/sim/world.py): with R the detector's responsivity (A/W), E the irradiance at full lamp
output (W per unit length across the beam), W the illuminated sample width, Δ the detector's
acceptance (rad) and ``lamp`` the lamp's output fraction at the reading,

    I − dark = R · E · lamp · W · f(φi, φr) · sin φi · sin φr · Δ        (A)

A reference (a Lambertian standard of albedo rho, f = rho/2, or the beam reflected by a mirror of
known reflectance) measures the instrument constant

    K = R · E · W · lamp_ref                                              (A)

at a lamp output ``lamp_ref`` (both stored in the reference record, with the acceptance Δ_ref in
degrees it was taken with). Then for any sample of the same width

    f = (I − dark) / (K · (lamp / lamp_ref) · sin φi · sin φr · Δ)         (1/rad)

and V per unit width follows from docs/conventions.md §3 (:func:`brdf_to_visible`).

Δ is the detector's acceptance. docs/conventions.md §3 makes it equal to the grid step s; the
conversion uses the acceptance the reference was taken with (``acceptance_deg`` in the record),
which is what the detector physically has, and logs a warning when ``step_deg`` differs (f is then
still right, but V per bin of width ``step_deg`` is not what the forward model bins).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from calibration.records import CalibrationRecord
from estimation.brdf import visible_from_brdf
from estimation.errors import InputError

log = logging.getLogger("calibration.convert")


def reference_constants(reference: CalibrationRecord) -> dict[str, float]:
    """K_A, its uncertainty, lamp_ref, acceptance_deg and standard_width of a reference record
    (InputError if the record is not a usable reference)."""
    if reference.kind != "reference":
        raise InputError(
            f"a {reference.kind!r} calibration of {reference.created} is not a reference "
            "(run `microbrdf calibrate reference`)"
        )
    K = reference.value("K_A")
    lamp_ref = reference.value("lamp_ref")
    acc = reference.value("acceptance_deg")
    if not (math.isfinite(K) and K > 0):
        raise InputError(f"reference calibration of {reference.created}: K_A = {K!r} is not > 0")
    if not (math.isfinite(lamp_ref) and lamp_ref > 0):
        raise InputError(f"reference calibration of {reference.created}: lamp_ref must be > 0")
    if not (math.isfinite(acc) and acc > 0):
        raise InputError(f"reference calibration of {reference.created}: acceptance_deg <= 0")
    width = float(reference.values.get("standard_width", 1.0))
    return {
        "K_A": K,
        "u_K_A": reference.uncertainty("K_A"),
        "lamp_ref": lamp_ref,
        "acceptance_deg": acc,
        "standard_width": width,
    }


def _denominator(phi_i_deg, phi_r_deg, lamp_output, c: dict[str, float], sample_width):
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    lamp = c["lamp_ref"] if lamp_output is None else np.asarray(lamp_output, dtype=float)
    width_ratio = 1.0 if sample_width is None else float(sample_width) / c["standard_width"]
    delta = math.radians(c["acceptance_deg"])
    return c["K_A"] * (lamp / c["lamp_ref"]) * width_ratio * np.sin(pi) * np.sin(pr) * delta


#: (step, acceptance) pairs already warned about: a run converts every point, and one line
#: says it (a line per point would flood the log)
_WARNED: set[tuple[float, float]] = set()


def _check_step(step_deg: float, c: dict[str, float]) -> None:
    if not (math.isfinite(step_deg) and step_deg > 0):
        raise InputError(f"step_deg must be a positive number, not {step_deg!r}")
    pair = (float(step_deg), float(c["acceptance_deg"]))
    if abs(step_deg - c["acceptance_deg"]) > 1e-9 * max(1.0, step_deg) and pair not in _WARNED:
        _WARNED.add(pair)
        log.warning(
            "grid step %g° differs from the detector acceptance %g° of the reference: f uses "
            "the acceptance; V binned at %g° will not match the forward model's bins",
            step_deg,
            c["acceptance_deg"],
            step_deg,
        )


def signal_to_brdf(
    signal_A,
    dark_A,
    phi_i_deg,
    phi_r_deg,
    lamp_output,
    reference: CalibrationRecord,
    step_deg: float,
    *,
    sample_width: float | None = None,
) -> np.ndarray:
    """Flatland BRDF f (1/rad) from the raw detector current (A), broadcasting over arrays.

    ``dark_A``: the dark current to subtract (a number or an array); ``lamp_output``: the lamp's
    output fraction at each reading (None: the reference's ``lamp_ref``); ``step_deg``: the grid
    step (checked against the reference's acceptance); ``sample_width``: the sample's width in
    the unit of the standard's width (None: the same width as the reference, which is what an
    overfilled flatland sample measured like the standard means)."""
    c = reference_constants(reference)
    _check_step(float(step_deg), c)
    net = np.asarray(signal_A, dtype=float) - np.asarray(dark_A, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return net / _denominator(phi_i_deg, phi_r_deg, lamp_output, c, sample_width)


def brdf_uncertainty(
    signal_A,
    u_signal_A,
    dark_A,
    u_dark_A,
    phi_i_deg,
    phi_r_deg,
    lamp_output,
    reference: CalibrationRecord,
    step_deg: float,
    *,
    u_lamp_output=0.0,
    sample_width: float | None = None,
) -> np.ndarray:
    """Standard uncertainty of :func:`signal_to_brdf` (1/rad), first order, independent terms:
    u_f² = (u_I² + u_dark²)/D² + f²·((u_K/K)² + (u_lamp/lamp)²), D the denominator.
    ``u_signal_A`` is the uncertainty of the mean reading (std / √n)."""
    c = reference_constants(reference)
    D = _denominator(phi_i_deg, phi_r_deg, lamp_output, c, sample_width)
    net = np.asarray(signal_A, dtype=float) - np.asarray(dark_A, dtype=float)
    lamp = c["lamp_ref"] if lamp_output is None else np.asarray(lamp_output, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = net / D
        rel2 = (c["u_K_A"] / c["K_A"]) ** 2 + (np.asarray(u_lamp_output, dtype=float) / lamp) ** 2
        u2 = (np.asarray(u_signal_A, float) ** 2 + np.asarray(u_dark_A, float) ** 2) / D**2
        return np.sqrt(u2 + f**2 * rel2)


def brdf_to_visible(f, phi_i_deg, phi_r_deg, step_deg: float, ior=None) -> np.ndarray:
    """V per unit width (docs/conventions.md §3 inverted with W = 1): divides out F(θd)·cos θd and
    the 1/(sin φi sin φr Δ) of the flatland BRDF. ``ior``: the sample's refractive index
    (None: F = 1, an ideal mirror)."""
    return visible_from_brdf(f, phi_i_deg, phi_r_deg, step_deg, width=1.0, n=ior)
