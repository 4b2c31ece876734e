"""The calibration procedures on the assembled simulated instrument (real drivers, wire-level
emulators; tests/calibration/conftest.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from calibration import procedures as P
from calibration.convert import brdf_to_visible, signal_to_brdf
from drivers.errors import LimitError
from drivers.sim.virtual_sample import LambertianStandard, ProfileSample
from estimation.csvio import read_profile
from estimation.forward import visible_measure_at

R, E = 0.5, 1e-3  # the rig's responsivity (A/W) and irradiance (full output)
EXAMPLES = Path(__file__).resolve().parents[2] / "config" / "examples"


def test_dark_equals_the_emulated_dark_current(rig):
    rec = P.run_dark(rig, n_average=200)
    dark = rig.meter.config.dark_a
    expected_noise = rig.meter.noise_std(dark)
    assert rec.kind == "dark" and rec.instrument == "test-rig"
    assert rec.uncertainty("dark_A") == pytest.approx(expected_noise / math.sqrt(200), rel=0.25)
    assert abs(rec.value("dark_A") - dark) < 4 * rec.uncertainty("dark_A")
    assert rec.value("noise_A") == pytest.approx(expected_noise, rel=0.2)
    assert not rig.lamp_emu.is_on


def test_reference_finds_the_instrument_constant(rig):
    dark = P.run_dark(rig, n_average=50)
    rec = P.run_reference(rig, rho=0.99, dark=dark, n_average=10)
    K_true = R * E * 1.0 * rec.value("lamp_ref")
    K, u = rec.value("K_A"), rec.uncertainty("K_A")
    assert 0 < u < 1e-3 * K
    assert abs(K - K_true) < 4 * u
    assert rec.value("acceptance_deg") == 1.0
    assert len(rec.arrays["phi_i"]) == len(P.DEFAULT_REFERENCE_GEOMETRY)
    assert not rig.lamp_emu.is_on
    assert isinstance(rig.sample, LambertianStandard) and rig.sample.rho == 0.5  # put back


def _measure(rig, pairs, n_average=1):
    """Acquire-like: move, read, lamp output — as the run engine records a point."""
    rows = []
    for pi, pr in pairs:
        got = rig.gonio.move({"light": pi, "detector": pr})
        r = rig.detector.read(n_average)
        rows.append((got["light"], got["detector"], r.value, rig.lamp.status().output))
    return (np.array(c) for c in zip(*rows, strict=True))


PAIRS = [(30, 60), (30, 150), (60, 120), (120, 150), (40, 50), (30, 100), (20, 160), (45, 90)]


def test_conversion_end_to_end_to_digit_precision(quiet_rig):
    """Quiet emulators: the standard's own signal converts back to rho/2 and a profile
    sample's signal to its forward-model V per unit width, to the meter's 7 digits."""
    rig = quiet_rig
    dark = P.run_dark(rig, n_average=5)
    ref = P.run_reference(rig, rho=0.9, dark=dark, n_average=1)
    assert ref.value("lamp_ref") == 1.0  # settled lamp, exact register
    rig.lamp.on(1.0)
    rig.lamp.wait_ready(5.0)
    rig.set_sample(LambertianStandard(0.9))
    pi, pr, sig, lamp = _measure(rig, PAIRS[1:4] + PAIRS[6:])
    f = signal_to_brdf(sig, dark.value("dark_A"), pi, pr, lamp, ref, 1.0)
    np.testing.assert_allclose(f, 0.45, rtol=2e-6)

    prof = read_profile(EXAMPLES / "v-groove.csv")
    rig.set_sample(ProfileSample(prof))
    pi, pr, sig, lamp = _measure(rig, PAIRS)
    rig.lamp.off()
    f = signal_to_brdf(sig, dark.value("dark_A"), pi, pr, lamp, ref, 1.0, sample_width=prof.width)
    V = brdf_to_visible(f, pi, pr, 1.0)
    expected = visible_measure_at(prof, pi, pr, 1.0) / prof.width
    assert np.count_nonzero(expected) >= 5
    np.testing.assert_allclose(V, expected, rtol=2e-6, atol=1e-6 * expected.max())


def test_lamp_off_after_an_error(rig):
    with pytest.raises(LimitError, match="soft limits"):
        P.run_reference(rig, rho=0.99, dark=2e-13, geometry=[(45.0, 135.0), (2.0, 100.0)])
    assert not rig.lamp_emu.is_on
    assert isinstance(rig.sample, LambertianStandard) and rig.sample.rho == 0.5


def test_mirror_zero_recovers_an_injected_detector_error(make_rig):
    rig = make_rig(zero_error_deg={"detector": 0.4})
    rec = P.run_mirror_zero(rig, phi_i_list=(25.0, 50.0, 75.0), span_deg=3.0, step_deg=0.1)
    assert rec.value("detector_zero_error_deg") == pytest.approx(0.4, abs=0.005)
    assert rec.uncertainty("detector_zero_error_deg") < 0.005
    assert rec.value("light_zero_error_deg") == 0.0  # the stated assumption (home)
    assert rec.value("detector_zero_offset_deg") == pytest.approx(90.4, abs=0.005)
    assert rec.value("beam_sigma_deg") == pytest.approx(0.3, abs=0.02)
    assert abs(rec.value("sum_slope")) < 1e-3
    assert not rig.lamp_emu.is_on


def test_mirror_zero_splits_the_arms_from_the_peak_heights(make_rig):
    rig = make_rig(zero_error_deg={"light": 0.3, "detector": -0.2})
    home = P.run_mirror_zero(rig, phi_i_list=(20.0, 40.0, 60.0, 80.0))
    # one mirror orientation fixes only the sum; 'home' puts it all on the detector arm
    assert home.value("sum_error_deg") == pytest.approx(0.1, abs=0.005)
    assert home.value("detector_zero_error_deg") == pytest.approx(0.1, abs=0.005)
    amp = P.run_mirror_zero(rig, phi_i_list=(20.0, 40.0, 60.0, 80.0), light_zero="amplitude")
    for axis, true in (("light", 0.3), ("detector", -0.2)):
        v, u = amp.value(f"{axis}_zero_error_deg"), amp.uncertainty(f"{axis}_zero_error_deg")
        assert abs(v - true) < max(4 * u, 0.01), (axis, v, u)
        assert u < 0.02


def test_direct_beam_agrees_with_the_diffuse_reference(make_rig):
    rig = make_rig(zero_error_deg={"light": 0.2, "detector": 0.1})
    zero = P.run_mirror_zero(rig, light_zero="amplitude")
    beam = P.run_direct_beam(rig, zero=zero)
    lamb = P.run_reference(rig, rho=0.99, dark=2e-13, zero=zero)
    for rec in (beam, lamb):
        K_true = R * E * rec.value("lamp_ref")
        assert rec.value("K_A") == pytest.approx(K_true, rel=2e-3)
    assert "method=direct_beam" in beam.notes


def test_detector_range_linear_with_unit_gains(rig):
    rec = P.run_detector_range(rig, dark=2e-13, n_average=5)
    assert rec.value("reference_range_A") == 2e-5
    gains = {k: v for k, v in rec.values.items() if k.startswith("gain_ratio_")}
    assert len(gains) >= 4  # the levels span four ranges
    for k, g in gains.items():
        assert abs(g - 1.0) < max(5 * rec.uncertainty(k), 1e-4), (k, g)
    assert abs(rec.value("nonlinearity_beta")) < 1e-4
    assert rec.value("max_rel_residual") < 1e-3
    S_true = R * E * 0.99 / 2 * math.sin(math.radians(60)) ** 2 * math.radians(1.0)
    assert rec.value("sensitivity_A") == pytest.approx(S_true, rel=1e-3)


def test_detector_range_sees_a_compressing_detector(make_rig):
    full = R * E * 0.99 / 2 * math.sin(math.radians(60)) ** 2 * math.radians(1.0)
    sat = full / 0.02  # 2 % compression at full scale: response s·(1 − s/sat)
    rig = make_rig(response=lambda s: s * (1.0 - s / sat))
    rec = P.run_detector_range(rig, dark=2e-13, n_average=5)
    assert rec.value("nonlinearity_beta") == pytest.approx(-0.02, abs=0.002)
    assert rec.value("max_rel_residual") > 5e-3
