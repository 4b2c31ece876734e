"""The instrument's angular response (estimation.response): the kernel on the grid against its
closed form, the convolution against a brute-force one, and an estimate of a slice measured
through a known aperture — with the response given, the scale and the rms slope of the
surface come back; without, the instrument's blur is taken for roughness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimation.fresnel import parse_index
from estimation.measured import MeasuredOptions, estimate_measured
from estimation.microfacet import lab_slice, slice_grid
from estimation.response import Response, apply_response, response_weights


@pytest.mark.parametrize("a, s, step", [(2.0, 0.3, 0.5), (1.0, 0.0, 0.25), (0.0, 0.4, 0.5)])
def test_weights_are_the_kernel_integrated_over_each_cell(a, s, step):
    w = response_weights(Response(a, s), step)
    m = np.arange(w.size) - w.size // 2
    assert w.size % 2 == 1 and np.allclose(w, w[::-1], rtol=0, atol=0)
    assert abs(w.sum() - 1.0) < 1e-12
    # the cells' variance is the kernel's plus Sheppard's Δ²/12 (binning a smooth density; a
    # bare box with its edges on cell boundaries is not smooth: within 7 %)
    var = float(np.sum(w * (m * step) ** 2))
    assert var == pytest.approx(a * a / 12 + s * s + step * step / 12, rel=0.03 if s else 0.07)
    # brute force: the kernel box(a) ⊛ N(0, s) sampled finely and integrated over each cell
    u = np.linspace(-(w.size // 2 + 0.5) * step, (w.size // 2 + 0.5) * step, 200_001)
    du = u[1] - u[0]
    box = (np.abs(u) <= a / 2).astype(float) / a if a else None
    if s:
        g = np.exp(-0.5 * (u / s) ** 2) / (math.sqrt(2 * math.pi) * s)
        k = np.convolve(box, g, mode="same") * du if box is not None else g
    else:
        k = box
    cells = np.floor((u - u[0]) / step).astype(int).clip(0, w.size - 1)
    ref = np.bincount(cells, k * du, minlength=w.size)
    assert np.max(np.abs(ref / ref.sum() - w)) < 2e-3


def test_identity_is_exact_and_rows_are_convolved_as_by_numpy():
    assert response_weights(Response(), 0.5).tolist() == [1.0]
    A = np.random.default_rng(0).random((7, 101))
    assert np.array_equal(apply_response(A, np.ones(1)), A)
    w = response_weights(Response(3.0, 0.5), 0.5)
    out = apply_response(A, w)
    ref = np.array([np.convolve(row, w, mode="same") for row in A])
    assert np.max(np.abs(out - ref)) < 1e-14
    # a peak away from the ends keeps its flux
    B = np.zeros((1, 101))
    B[0, 50] = 1.0
    assert apply_response(B, w).sum() == pytest.approx(1.0, abs=1e-12)


def test_bad_response_is_refused():
    with pytest.raises(ValueError, match="aperture_deg"):
        Response(aperture_deg=-1.0)
    with pytest.raises(ValueError, match="divergence_deg"):
        Response(divergence_deg=math.nan)


def test_a_slice_measured_through_an_aperture_gives_back_the_surface():
    """Beckmann α = 0.012 (rms slope α/√2 per direction), metal, 0.5° steps, 7 incidences,
    seen through a 2° aperture and 0.3° of divergence, 1 % noise."""
    step, n = 0.5, parse_index("1.2+7.3j")
    inc = np.round(np.linspace(10.0, 70.0, 7) / step) * step
    ti, to, f = lab_slice("mixture", [("beckmann", 0.012, 1.0)], step, inc, n=n)
    g0 = slice_grid(ti, to, f, step)
    measured = np.isfinite(g0)
    resp = Response(2.0, 0.3)
    seen = apply_response(np.where(measured, g0, 0.0), response_weights(resp, step))
    noisy = seen * (1 + 0.01 * np.random.default_rng(7).standard_normal(seen.shape))
    y = np.where(measured, noisy, np.nan)
    truth = 0.012 / math.sqrt(2.0)

    def run(r):
        opts = MeasuredOptions(quantity="brdf3d", ior=n, response=r, time_budget_s=3.0)
        est = estimate_measured(y, step, opts)
        return est, est.report()

    est, rep = run(resp)
    assert rep["instrument_response"]["aperture_deg"] == 2.0
    assert est.scale == pytest.approx(1.0, abs=0.05)
    assert rep["rough"]["rms_slope"] == pytest.approx(truth, rel=0.10)
    est0, rep0 = run(None)
    assert "instrument_response" not in rep0
    assert abs(est0.scale - 1.0) > 0.10  # the blur taken for the surface's
    assert rep0["rough"]["rms_slope"] > 1.15 * truth


def test_a_scale_far_from_one_is_explained():
    """A peak narrower than the grid step is named as the reason a scale is off; the floor's
    trade with the tails when the floor check could not tell them apart; calibration always."""
    from estimation.measured import scale_reasons, unresolved_peaks

    phi = np.arange(1.0, 180.0, 1.0)
    y = np.full((phi.size, phi.size), np.nan)
    y[30] = 1.0 + np.exp(-0.5 * ((phi - 150.0) / 3.0) ** 2)  # resolved: neighbours close
    y[60, 40:100] = 1.0
    y[60, 70] = 10.0  # the top sample 10× both neighbours
    mask = np.isfinite(y)
    peaks = unresolved_peaks(y, mask, phi)
    assert list(peaks) == [f"{phi[60]:.10g}"] and peaks[f"{phi[60]:.10g}"] == pytest.approx(10)
    why = scale_reasons(y, mask, phi, {"told_apart": False, "scale": 0.9}, False, "brdf3d")
    assert len(why) == 3
    assert "unresolved" in why[0] and "--aperture-deg" in why[0]
    assert "scale 0.9 with the tails alone" in why[1] and "not calibrated in 1/sr" in why[2]
    only = scale_reasons(np.where(mask, 1.0, np.nan), mask, phi, None, True, "brdf3d")
    assert only == ["or the input is not calibrated in 1/sr"]
