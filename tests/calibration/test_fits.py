"""The calibration fits on synthetic data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.fits import (
    current_range,
    fit_light_zero_from_amplitudes,
    fit_linearity,
    fit_mirror_peak,
    fit_proportional,
    fit_zero_sum,
    mirror_peak,
)
from drivers.sim.virtual_sample import MirrorSample


def test_peak_fit_recovers_the_centre_between_samples_where_argmax_cannot():
    """The mirror's own power model, sampled coarsely (0.25°) with the peak between samples."""
    m = MirrorSample(beam_divergence_deg=0.3)
    phi_i = 37.0
    true_center = 180.0 - phi_i  # 143
    offset = 0.113
    phi_r = np.arange(140.0, 146.01, 0.25) - offset
    sig = 0.5 * m.power(phi_i, phi_r, irradiance=1e-3, acceptance_deg=1.0) + 2e-13
    fit = fit_mirror_peak(phi_r, sig, 1.0)
    assert fit.center == pytest.approx(true_center, abs=1e-6)
    assert fit.sigma == pytest.approx(0.3, rel=1e-4)
    assert fit.amplitude == pytest.approx(0.5 * 1e-3 * np.sin(np.radians(phi_i)), rel=1e-6)
    argmax = phi_r[np.argmax(sig)]
    assert abs(argmax - true_center) > 0.05  # the argmax is off by a good part of a step


def test_peak_fit_with_noise_gives_honest_uncertainty():
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(30):
        c = 120.0 + rng.uniform(-0.3, 0.3)
        x = np.arange(118.0, 122.01, 0.1)
        y = mirror_peak(x, 1e-6, c, 0.25, 1e-12, 1.0) + rng.normal(0, 1e-9, x.size)
        f = fit_mirror_peak(x, y, 1.0)
        errs.append((f.center - c) / f.u_center)
    pull = np.std(errs)
    assert 0.6 < pull < 1.5


def test_flat_scan_is_refused():
    from estimation.errors import InputError

    with pytest.raises(InputError, match="no peak"):
        fit_mirror_peak(np.arange(10.0), np.ones(10), 1.0)


def test_zero_sum_and_slope():
    phi_i = np.array([20.0, 35.0, 50.0, 65.0])
    c = 180.0 - phi_i - 0.25
    z = fit_zero_sum(phi_i, c, np.full(4, 0.001))
    assert z.sum_error == pytest.approx(0.25, abs=1e-12)
    assert z.slope == pytest.approx(0.0, abs=1e-12)
    # a detector arm whose scale is 0.2 % off: the sum drifts with phi_i
    c2 = (180.0 - phi_i) * 1.002
    z2 = fit_zero_sum(phi_i, c2, np.full(4, 0.001))
    assert z2.slope == pytest.approx(-0.002, rel=1e-6)


def test_light_zero_from_amplitudes():
    phi_i = np.array([20.0, 35.0, 50.0, 65.0, 80.0])
    A = 4e-4 * np.sin(np.radians(phi_i + 0.3))
    fit = fit_light_zero_from_amplitudes(phi_i, A, np.full(5, 1e-9))
    assert fit.light_error == pytest.approx(0.3, abs=1e-6)
    assert fit.C == pytest.approx(4e-4, rel=1e-8)


def test_proportional_fit():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    rng = np.random.default_rng(0)
    y = 2.5 * x + rng.normal(0, 0.01, 4)
    f = fit_proportional(x, y, np.full(4, 0.01))
    assert f.K == pytest.approx(2.5, abs=5 * f.u_K)
    assert 0 < f.u_K < 0.01


def test_ranges_and_linearity():
    assert list(current_range([1e-9, 2.09e-9, 2.2e-9, 3e-6, 1.0])) == [2e-9, 2e-9, 2e-8, 2e-5, 2e-2]
    x = np.array([1.0, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01])
    y = 3e-6 * x * (1 - 0.02 * x)
    rng = current_range(y)
    y = np.where(rng == 2e-7, y * 1.01, y)  # the 200 nA range reads 1 % high
    lin = fit_linearity(x, y, 1e-6 * y, rng)
    assert lin.reference_range_A == 2e-5
    ratio, u = lin.gain_ratios[2e-7]
    assert ratio == pytest.approx(1.01 * (1 - 0.02 * 0.1) / (1 - 0.02 * 1.0), rel=3e-3)
    assert lin.beta < -0.005
