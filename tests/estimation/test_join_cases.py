"""Exact-data sections that each exercise one rule of the join or of the face extraction
(docs/estimator.md), with the forward model as the judge: the estimate's V must match the input
to 1e-6 of max V. Each case is a random section of the experiment's generator that an earlier
version of the estimator got wrong, kept with the rule it needs."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.estimator import EstimateOptions, estimate_profile, extract_faces
from estimation.experiment import fully_visible, random_section
from estimation.faces import estimate_noise, half_vector_lines
from estimation.forward import visible_measure
from estimation.profile import Profile


def from_facets(alpha_deg, lengths) -> Profile:
    a = np.radians(alpha_deg)
    L = np.asarray(lengths, float)
    w = np.stack([L * np.sin(a), -L * np.cos(a)], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    return Profile(v[:, 0], v[:, 1])


CASES = {
    # an opposite-side run that is two shadows at once (one at each end of the 69.5° face):
    # concurrent, yet at no vertex; the join accepts it through a vertex pair
    "double shadow": (
        [109.0, 27.0, 69.5, 104.0, 97.5, 49.5, 156.0],
        [1.409959, 0.543067, 1.322706, 0.915384, 1.329804, 0.509955, 0.865046],
    ),
    # the first face's end is hidden; a later face's left occluder, not its own right one,
    # fixes how long it is
    "open face closed by a later left occluder": (
        [23.0, 89.5, 132.0, 28.5, 48.5, 102.0, 116.5],
        [1.488695, 0.682943, 1.463019, 1.300917, 0.98126, 1.313534, 1.102849],
    ),
    # every facet fully visible, but a run merged from two occluders once gave a normal off
    # the bin centre
    "merged run must not move a normal": (
        [19.0, 95.0, 105.0, 69.5, 140.5, 95.5, 17.5, 91.0],
        [1.136378, 1.341221, 0.786784, 1.021331, 1.406119, 1.20296, 0.706722, 1.466493],
    ),
    # a hidden wall (164.5°) after a face whose end is hidden: filler closed by that face's
    # right occluder
    "filler after an open face": (
        [63.0, 128.0, 30.0, 164.5, 101.5, 137.0, 19.5],
        [0.527188, 0.74008, 1.474689, 0.581032, 0.641701, 1.073077, 1.273972],
    ),
    # a hidden facet whose far wall is occluded by the groove's own rim (the current end)
    "filler from the rim": (
        [75.0, 126.0, 141.0, 106.5, 32.0, 155.0],
        [0.717642, 1.214886, 0.610527, 1.491745, 0.521682, 1.490973],
    ),
    # an opposite-side run that only looked concurrent under the bin's tolerance
    "loose run rejected": (
        [36.0, 152.0, 95.5, 49.5, 72.0, 112.0],
        [0.946794, 0.508664, 0.560366, 1.181978, 1.192413, 1.075209],
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_case_reproduces_v(name):
    truth = from_facets(*CASES[name])
    V = visible_measure(truth, 1.0)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=10.0))
    assert est.noise == (0.0, 0.0)  # exact data are read as exact
    assert np.max(np.abs(est.V_model - V)) <= 1e-6 * V.max(), est.notes


def test_fully_visible_case_is_recovered_and_normals_stay_on_their_bins():
    truth = from_facets(*CASES["merged run must not move a normal"])
    assert fully_visible(truth, 1.0).all()
    V = visible_measure(truth, 1.0)
    faces = extract_faces(V, 1.0, (0.0, 0.0), float(V.max()))
    np.testing.assert_allclose(
        sorted(f.alpha_deg for f in faces), sorted(truth.alpha_deg), atol=1e-6
    )
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=10.0))
    got = np.stack([est.profile.x, est.profile.z], 1)
    want = np.stack([truth.x, truth.z], 1)
    assert got.shape == want.shape
    assert np.max(np.abs(got - want)) <= 1e-6 * truth.width


def test_noise_estimate_is_zero_for_exact_data():
    rng = np.random.default_rng(5)
    for _ in range(40):
        V = visible_measure(random_section(rng, 1.0), 1.0)
        assert estimate_noise(V, half_vector_lines(V, 1.0)) == (0.0, 0.0)


@pytest.mark.parametrize("rel", [0.003, 0.01, 0.03])
def test_noise_estimate_from_reciprocal_pairs(rel):
    """Both orders measured with independent noise: the estimate is the noise of a
    reciprocity-averaged value, rel/√2 and floor/√2."""
    rng = np.random.default_rng(6)
    got = []
    for _ in range(12):
        V = visible_measure(random_section(rng, 1.0), 1.0)
        top = V.max()
        data = V * (1 + rel * rng.standard_normal(V.shape))
        data += 1e-3 * top * rng.standard_normal(V.shape)
        floor, r = estimate_noise(data, half_vector_lines(data, 1.0))
        got.append((floor / top, r))
    floor, r = np.median(np.array(got), axis=0)
    assert r == pytest.approx(rel / np.sqrt(2), rel=0.15)
    assert floor == pytest.approx(1e-3 / np.sqrt(2), rel=0.15)


def test_noise_estimate_one_sided_plan():
    """Only phi_i < phi_r measured: the plateau scatter gives the relative noise."""
    rng = np.random.default_rng(7)
    got = []
    for _ in range(12):
        V = visible_measure(random_section(rng, 1.0), 1.0)
        data = V * (1 + 0.01 * rng.standard_normal(V.shape))
        data[np.tril_indices(V.shape[0])] = np.nan
        got.append(estimate_noise(data, half_vector_lines(data, 1.0))[1])
    assert np.median(got) == pytest.approx(0.01, rel=0.25)
