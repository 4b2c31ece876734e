"""The estimator: hand-built cases with known answers, round trips, noise and gaps, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from app.cli import main
from estimation.brdf import brdf_from_visible
from estimation.csvio import read_profile, write_brdf
from estimation.estimator import EstimateOptions, estimate_profile
from estimation.experiment import fully_visible, instrument_mask, random_section
from estimation.forward import eq8_parts, visible_measure
from estimation.grid import grid_angles
from estimation.profile import Profile


def from_facets(alpha_deg, lengths):
    """A profile from facet normal angles (degrees) and lengths, starting at (0, 0)."""
    a = np.radians(alpha_deg)
    L = np.asarray(lengths, float)
    w = np.stack([L * np.sin(a), -L * np.cos(a)], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    return Profile(v[:, 0], v[:, 1])


def vertices(p):
    return np.stack([p.x - p.x[0], p.z - p.z[0]], 1)


def assert_recovered(truth, est, tol=1e-6):
    got, want = vertices(est.profile), vertices(truth)
    assert got.shape == want.shape
    assert np.max(np.abs(got - want)) <= tol * truth.width


HAND_BUILT = {
    "v-groove": ([45.0, 135.0], [1.0, 1.0]),
    "v-groove between lands": ([90.0, 50.0, 130.0, 90.0], [0.6, 1.0, 1.0, 0.5]),
    "step": ([91.0, 150.0, 89.5, 40.0], [1.0, 0.7, 1.2, 0.5]),
    "asymmetric sawtooth": ([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0]),
}


@pytest.mark.parametrize("name", sorted(HAND_BUILT))
def test_hand_built_sections_are_recovered_exactly(name):
    truth = from_facets(*HAND_BUILT[name])
    V = visible_measure(truth, 1.0)
    est = estimate_profile(V, 1.0)
    assert np.max(np.abs(est.V_model - V)) <= 1e-9 * V.max()
    if est.joins_reproducing == 1:
        assert_recovered(truth, est)
    else:  # the BRDF cannot tell the joins apart: the report must say so
        assert est.report()["join"]["ambiguous"]


def test_v_groove_occluders_are_the_rims():
    truth = from_facets([45.0, 135.0], [1.0, 1.0])
    est = estimate_profile(visible_measure(truth, 1.0), 1.0)
    rims = np.array([[0.0, 0.0], [np.sqrt(2), 0.0]])
    found = est.occluders_abs
    assert len(found) >= 2
    for occ in found:  # every occluder is one of the two rims
        assert np.min(np.hypot(*(rims - occ).T)) < 1e-9


def test_facet_the_light_never_reaches_still_reproduces_v():
    # the first facet is a steep wall at the bottom of a groove: no pair sees it, so no main face
    # shows it; the join needs a filler facet and the groove's depth is not decided by V
    truth = from_facets(
        [28.0, 164.0, 130.5, 93.0, 43.5, 60.5, 127.0],
        [1.273, 1.478, 1.090, 0.820, 0.688, 1.173, 0.695],
    )
    V = visible_measure(truth, 1.0)
    vis = fully_visible(truth, 1.0)
    assert not vis[0]
    est = estimate_profile(V, 1.0)
    assert len(est.faces) == truth.n_facets - 1
    assert np.max(np.abs(est.V_model - V)) <= 1e-6 * V.max()
    assert any("filler" in n for n in est.notes)


def test_rule_for_usable_pairs_same_side():
    """With both directions on one side of the zenith the loss d − V is the shadow of the more
    grazing direction alone (d_m(r,i) − d_c = 0), which is why those pairs may use eq. 12."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = random_section(rng, 2.0)
        P = eq8_parts(p, 2.0)
        phi = grid_angles(2.0)
        pi, pr = np.meshgrid(phi, phi, indexing="ij")
        left = (pi < pr) & (pr <= 90) & (P.d > 0)
        right = (pi > pr) & (pr >= 90) & (P.d > 0)
        # phi_i the more grazing one on the left side (lower), and on the right side (higher)
        assert np.allclose((P.d - P.V)[left], P.dm_i[left], atol=1e-12)
        assert np.allclose((P.d - P.V)[right], P.dm_i[right], atol=1e-12)


def test_round_trip_on_generated_sections():
    rng = np.random.default_rng(11)
    reproduced = recovered_determined = determined = 0
    n = 24
    for _ in range(n):
        truth = random_section(rng, 1.0)
        V = visible_measure(truth, 1.0)
        est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0))
        reproduced += np.max(np.abs(est.V_model - V)) <= 1e-6 * V.max()
        if fully_visible(truth, 1.0).all() and est.joins_reproducing == 1:
            determined += 1
            got, want = vertices(est.profile), vertices(truth)
            recovered_determined += (
                got.shape == want.shape and np.max(np.abs(got - want)) <= 1e-6 * truth.width
            )
    assert determined >= 4
    assert recovered_determined == determined
    # measured: 22 of these 24 (16 at the end of the first session; docs/experiments.md has the
    # large-sample figures); a floor against regressions, not the goal (99 %)
    assert reproduced >= 0.8 * n


def test_noise_and_instrument_gaps():
    truth = from_facets([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0])
    V = visible_measure(truth, 1.0)
    rng = np.random.default_rng(0)
    data = V * (1 + 0.01 * rng.standard_normal(V.shape)) + 1e-3 * V.max() * rng.standard_normal(
        V.shape
    )
    data[~instrument_mask(1.0)] = np.nan
    est = estimate_profile(data, 1.0)
    assert est.missing_samples == int((~instrument_mask(1.0)).sum())
    assert est.noise[1] == pytest.approx(0.01, rel=0.5)
    assert est.refined
    assert_recovered(truth, est, tol=0.005)
    assert est.vertex_std is not None and np.all(est.vertex_std[1:] > 0)
    rel_l2 = np.linalg.norm(est.V_model - V) / np.linalg.norm(V)
    assert rel_l2 < 0.05


def test_missing_samples_are_not_bad_input():
    truth = from_facets([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0])
    V = visible_measure(truth, 1.0)
    rng = np.random.default_rng(2)
    V[rng.random(V.shape) < 0.1] = np.nan
    est = estimate_profile(V, 1.0)
    assert est.missing_samples > 0
    m = np.isfinite(V)
    assert np.max(np.abs(est.V_model - V)[m]) <= 1e-6 * np.nanmax(V)


def test_cli_estimate_from_physical_brdf_gives_unit_width(tmp_path):
    truth = from_facets([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0]).scaled(3.7)
    phi = grid_angles(1.0)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    f = brdf_from_visible(visible_measure(truth, 1.0), pi, pr, 1.0, truth.width, 1.5)
    src = tmp_path / "f.csv"
    write_brdf(src, phi, f)
    out, rep = tmp_path / "p.csv", tmp_path / "r.json"
    args = ["estimate", str(src), "--out", str(out), "--report", str(rep)]
    assert main([*args, "--quantity", "brdf", "--ior", "1.5"]) == 0
    est = read_profile(out)
    assert est.x[0] == 0 and est.z[0] == 0
    assert est.width == pytest.approx(1.0, abs=1e-9)
    want = vertices(truth) / truth.width
    assert np.max(np.abs(vertices(est) - want)) < 1e-6
    report = json.loads(rep.read_text())
    assert report["facets_found"] == 4
    assert report["residual_max"] <= 1e-6 * np.max(f)


BAD = {
    "empty": ("", "is empty"),
    "header only": ("phi_i_deg,phi_r_deg,value\n", "no samples"),
    "all zeros": ("phi_i_deg,phi_r_deg,value\n10,20,0\n20,10,0\n", "every value is zero"),
    "negative": ("phi_i_deg,phi_r_deg,value\n10,20,1\n20,10,-0.5\n", "negative"),
    "all nan": ("phi_i_deg,phi_r_deg,value\n10,20,nan\n20,10,\n", "no sample has a value"),
    "off grid": (
        "phi_i_deg,phi_r_deg,value\n10,20,1\n20,10,1\n10,25.123456,1\n",
        "on no grid step",
    ),
    "too fine": ("phi_i_deg,phi_r_deg,value\n10,20,1\n10,20.0000001,1\n", "finer than"),
    "huge value": ("phi_i_deg,phi_r_deg,value\n10,20,1e308\n20,10,1\n", "out of range"),
    "zenith out of range": (
        "theta_i_deg,theta_o_deg,value\n10,95,1\n20,10,1\n",
        "outside -90..90",
    ),
    "not a number": ("phi_i_deg,phi_r_deg,value\n10,x,1\n", "not a number"),
    "missing column": ("phi_i_deg,value\n10,1\n", "no column 'phi_r_deg'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_brdf_input_exits_2_with_one_line(tmp_path, case):
    text, message = BAD[case]
    src = tmp_path / "b.csv"
    src.write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "app", "estimate", str(src), "--out", str(tmp_path / "o.csv")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(src) in lines[0] and message in lines[0], r.stderr
    assert not (tmp_path / "o.csv").exists()


def test_incremental_estimator_reuses_the_join_and_notices_change():
    from estimation.incremental import IncrementalEstimator

    truth = from_facets([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0])
    V = visible_measure(truth, 1.0)
    rng = np.random.default_rng(4)
    order = rng.permutation(V.size)
    data = np.full_like(V, np.nan)
    data.flat[order[: int(0.6 * V.size)]] = V.flat[order[: int(0.6 * V.size)]]
    inc = IncrementalEstimator(1.0)
    first = inc.update(data)
    for k in range(5):  # new samples arrive: same faces, the join is kept
        data.flat[order[int(0.6 * V.size) + k]] = V.flat[order[int(0.6 * V.size) + k]]
        est = inc.update(data)
        assert np.array_equal(vertices(est.profile), vertices(first.profile))
    assert inc.reuses == 5 and inc.full_runs == 1
    full = estimate_profile(data, 1.0)
    assert np.max(np.abs(vertices(full.profile) - vertices(est.profile))) < 1e-9
    # a different sample (another profile) changes the faces: a full run
    other = visible_measure(from_facets([70.0, 110.0], [1.0, 1.0]), 1.0)
    inc.update(other)
    assert inc.full_runs == 2
