"""Signal → f → V against the physics of the simulated detector signal (no devices here):
I = R · P · lamp + dark with P the virtual sample's power (drivers/sim/virtual_sample.py)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from calibration.convert import brdf_to_visible, brdf_uncertainty, signal_to_brdf
from calibration.records import CalibrationRecord
from drivers.sim.virtual_sample import LambertianStandard, ProfileSample
from estimation.csvio import read_profile
from estimation.errors import InputError
from estimation.forward import visible_measure_at

R, E, S = 0.5, 1e-3, 1.0  # responsivity A/W, irradiance at full output, acceptance (deg)
DARK = 2e-13
LAMP_REF = 0.97
EXAMPLES = Path(__file__).resolve().parents[2] / "config" / "examples"


def _reference(K=R * E * 1.0 * LAMP_REF, u_K=0.0, acceptance=S, width=1.0):
    return CalibrationRecord(
        kind="reference",
        instrument="t",
        values={
            "K_A": K,
            "lamp_ref": LAMP_REF,
            "acceptance_deg": acceptance,
            "standard_width": width,
        },  # fmt: skip
        uncertainties={"K_A": u_K},
    )


def _signal(sample, pi, pr, lamp):
    return R * sample.power(pi, pr, irradiance=E, acceptance_deg=S) * lamp + DARK


GRID_I, GRID_R = np.meshgrid([20.0, 33.3, 50.0, 71.0], [80.0, 101.5, 140.0, 165.0])


def test_lambertian_signal_converts_back_to_rho_over_2():
    std = LambertianStandard(0.8)
    lamp = np.linspace(0.9, 1.0, GRID_I.size).reshape(GRID_I.shape)
    sig = _signal(std, GRID_I, GRID_R, lamp)
    f = signal_to_brdf(sig, DARK, GRID_I, GRID_R, lamp, _reference(), S)
    np.testing.assert_allclose(f, 0.4, rtol=1e-12)


def test_profile_signal_converts_back_to_visible_measure_per_unit_width():
    prof = read_profile(EXAMPLES / "v-groove.csv")
    assert prof.width == 4.0
    sample = ProfileSample(prof)
    pi = np.array([30.0, 30.0, 60.0, 120.0, 40.0, 30.0, 20.0])
    pr = np.array([60.0, 150.0, 120.0, 150.0, 50.0, 100.0, 160.0])
    sig = _signal(sample, pi, pr, 1.0)
    f = signal_to_brdf(sig, DARK, pi, pr, 1.0, _reference(), S, sample_width=prof.width)
    V = brdf_to_visible(f, pi, pr, S)
    expected = visible_measure_at(prof, pi, pr, S) / prof.width
    assert np.count_nonzero(expected) >= 4
    np.testing.assert_allclose(V, expected, rtol=1e-12, atol=1e-15)


def test_same_width_default_gives_V_over_standard_width():
    prof = read_profile(EXAMPLES / "v-groove.csv")
    sig = _signal(ProfileSample(prof), 30.0, 150.0, 1.0)
    f_default = signal_to_brdf(sig, DARK, 30.0, 150.0, 1.0, _reference(), S)
    f_width = signal_to_brdf(sig, DARK, 30.0, 150.0, 1.0, _reference(), S, sample_width=4.0)
    assert f_default == pytest.approx(4.0 * f_width, rel=1e-12)


def test_uncertainty_propagation():
    ref = _reference(u_K=R * E * LAMP_REF * 0.01)  # 1 % on K
    std = LambertianStandard(0.5)
    sig = _signal(std, 45.0, 135.0, LAMP_REF)
    u = brdf_uncertainty(sig, 0.0, DARK, 0.0, 45.0, 135.0, LAMP_REF, ref, S)
    assert u == pytest.approx(0.25 * 0.01, rel=1e-9)
    # signal noise alone: u_f = u_I / D, with D = K sin sin Δ
    u_I = 1e-9
    u2 = brdf_uncertainty(sig, u_I, DARK, 0.0, 45.0, 135.0, LAMP_REF, _reference(), S)
    D = R * E * LAMP_REF * 0.5 * math.radians(S)
    assert u2 == pytest.approx(u_I / D, rel=1e-9)


def test_not_a_reference_is_refused():
    dark = CalibrationRecord(kind="dark", instrument="t", values={"dark_A": 1e-13})
    with pytest.raises(InputError, match="is not a reference"):
        signal_to_brdf(1e-6, 0.0, 45.0, 135.0, 1.0, dark, S)


def test_step_other_than_acceptance_warns(caplog):
    with caplog.at_level(logging.WARNING, logger="calibration.convert"):
        f5 = signal_to_brdf(1e-6, 0.0, 45.0, 135.0, 1.0, _reference(), 5.0)
    assert "differs from the detector acceptance" in caplog.text
    f1 = signal_to_brdf(1e-6, 0.0, 45.0, 135.0, 1.0, _reference(), 1.0)
    assert f5 == f1  # f uses the acceptance the reference was taken with
