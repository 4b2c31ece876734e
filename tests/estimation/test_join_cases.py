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
    # a groove whose walls are both partial: the open wall's right occluder is the far wall's
    # end, which fixes both extensions
    "groove with two partial walls": (
        [15.0, 147.0, 18.0, 23.0],
        [1.196895, 0.839031, 1.411991, 1.466067],
    ),
    # two open faces with a hidden wall between them, and a groove bottom where two partial
    # faces meet (the filler there collapses)
    "nested open faces": (
        [23.0, 66.5, 162.5, 61.5, 154.5],
        [1.432996, 0.986138, 0.679512, 0.741044, 0.91353],
    ),
    # the far wall's left occluder is the open face's own hidden end
    "far wall hangs off an open face": (
        [41.5, 134.0, 19.5, 158.0],
        [1.35529, 1.104053, 0.611577, 1.428545],
    ),
    # an opposite-side run that only looked concurrent under the bin's tolerance
    "loose run rejected": (
        [36.0, 152.0, 95.5, 49.5, 72.0, 112.0],
        [0.946794, 0.508664, 0.560366, 1.181978, 1.192413, 1.075209],
    ),
    # a hidden wall (161.7°) whose top both the open first face's and the 76.7° face's right
    # occluders are: the two pending occluders meeting fixes the open face, and a filler
    # reaches the shared point
    "hidden wall at two faces' occluders": (
        [22.308273, 76.667869, 161.720363, 35.574578],
        [1.46439, 0.977538, 1.023811, 0.574091],
    ),
    "hidden wall, on the grid": (
        [19.0, 69.0, 146.5, 25.0, 125.5],
        [1.244446, 1.027139, 0.590271, 1.233769, 0.627595],
    ),
    # two fillers: the right join is not the first by its unrefined residual, and a filler
    # that the refinement let turn visible looked exact on the faces' bins alone
    "fillers refined for each candidate, kept unseen": (
        [33.0, 65.0, 155.5, 155.0, 84.5, 78.5],
        [1.321106, 0.855928, 0.789699, 1.0917, 1.118194, 1.359822],
    ),
    # normals off their bins' centres (the off-grid generator): the 145.88° face's normal is
    # fixed by its shadows, yet its left occluder sits on a vertex placed through the 78.24°
    # face, known only to its bin, so the tolerance must carry the whole chain's error
    "off-centre normals, error carried by the chain": (
        [159.479105, 78.237585, 145.880326],
        [0.827829, 0.576703, 1.426663],
    ),
    # off-centre normals and a facet the light never reaches: the filler is refined with the
    # faces, as a free vector
    "off-centre normals around a filler": (
        [87.923802, 23.301824, 129.430569, 153.757765],
        [1.498426, 0.636714, 0.838997, 0.800906],
    ),
    # the right join at once, but refining every length and normal wandered off: the lengths
    # of faces seen whole and the normals fixed by shadows are held
    "off-centre normals, the known held": (
        [153.192594, 47.364687, 43.923967, 128.60481, 59.397708],
        [1.232248, 1.479889, 0.862098, 1.037035, 0.521004],
    ),
    # the right join, but trf crawled (normals near their bins' bounds): dogbox converges
    "off-centre normals near the bounds, four facets": (
        [15.214057, 129.694864, 125.990251, 23.47738],
        [1.166993, 1.358755, 0.837298, 1.293655],
    ),
    "off-centre normals near the bounds, seven facets": (
        [22.260061, 50.028442, 61.495319, 100.548999, 88.114789, 123.51237, 21.031519],
        [0.991784, 1.115207, 0.748127, 1.052613, 1.172387, 0.691113, 1.490367],
    ),
    "off-centre normals, five facets": (
        [59.622998, 87.09174, 25.902444, 21.188083, 99.317813],
        [0.517821, 0.873358, 1.168452, 1.446173, 1.008645],
    ),
    # the last facet is never lit: four unmet right occluders all meet at the profile's end,
    # which a trailing filler reaches (it was allowed only for one unmet occluder)
    "trailing filler where every unmet occluder meets": (
        [62.0, 32.0, 112.0, 16.0, 25.0, 71.0, 149.0],
        [1.172246, 1.212093, 1.041828, 0.967499, 1.472492, 1.071827, 0.906198],
    ),
    # a leading filler whose only evidence is an opposite-side run's left reading
    "leading filler from an either run's left reading": (
        [25.0, 103.0, 160.0, 65.5, 145.5, 133.0],
        [0.738645, 0.905153, 1.111251, 0.677549, 1.281476, 0.826313],
    ),
    # two hidden facets in a row: one straight filler between the faces is lit; a groove
    # below it (a vertex V cannot see) is not
    "two hidden facets: a groove under a lit filler": (
        [24.5, 164.5, 137.5, 162.0, 150.5, 61.5, 130.0, 86.0],
        [1.34666, 0.875496, 1.129194, 0.767581, 0.90103, 0.998279, 0.674776, 0.886654],
    ),
    # a face whose end hides, closed only by later faces' opposite-side left readings
    "open face closed by an either run's left reading": (
        [108.5, 37.5, 104.5, 117.5, 157.5, 94.5, 111.5],
        [0.667876, 0.9672, 0.577632, 0.554552, 1.01934, 1.127996, 0.560518],
    ),
    # the right join is found but ranks 26th before its filler is relaxed: every filler join
    # is relaxed before ranking
    "filler join relaxed before ranking": (
        [32.0, 46.0, 155.5, 64.5, 63.5, 43.5, 56.5, 149.5],
        [0.991405, 1.399006, 0.772299, 1.32628, 1.490782, 0.528923, 1.427953, 0.539356],
    ),
    # a face with a hidden start and no occluder of its own: its end is the vertex an earlier
    # face's pending right occluder waits for
    "hidden start ending at a pending occluder": (
        [130.0, 149.5, 18.5, 43.5, 113.0, 156.0],
        [1.459742, 1.102022, 1.457172, 0.523307, 0.969475, 0.645983],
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
    """Both orders measured with independent noise: the estimate is the noise of one sample,
    from the differences of reciprocal pairs."""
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
    assert r == pytest.approx(rel, rel=0.15)
    assert floor == pytest.approx(1e-3, rel=0.15)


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


def test_refinement_cut_by_its_work_budget_keeps_its_best_point():
    """A refinement stopped by its work budget returns the best parameters it evaluated, not its
    starting point, and stops at the same evaluation on every run (counted work, no clock)."""
    import estimation.refine as refine_mod
    from estimation.budget import WorkBudget, active
    from estimation.estimator import FaceEstimate

    truth = from_facets([60.0, 135.0, 45.0, 120.0], [1.0, 1.2, 0.8, 1.0])
    V = visible_measure(truth, 1.0)
    # a start off by 5 % in every length: far from the optimum, inside the bins
    faces = [
        FaceEstimate(int(round(2 * a)), a, a, 1.05 * L, 0)
        for a, L in zip(truth.alpha_deg, truth.lengths, strict=True)
    ]
    start = from_facets(truth.alpha_deg, 1.05 * truth.lengths)
    start_rms = float(np.sqrt(np.mean((visible_measure(start, 1.0) - V) ** 2)))

    cuts = []
    for _ in range(2):
        budget = WorkBudget(10.0)
        with active(budget):
            # ~20 evaluations' work (one evaluation of 4 facets: ~100 units)
            stop = budget.used + 4000.0
            cut = refine_mod.refine_profile(V, 1.0, faces, (0.0, 0.0), uncertainty=False, stop=stop)
        assert not budget.guard_fired
        assert 4000.0 <= budget.used <= 6000.0
        cuts.append(cut)
    cut = cuts[0]
    assert not cut.success  # the budget stopped it
    assert cut.rms < 0.5 * start_rms
    np.testing.assert_array_equal(cuts[0].profile.x, cuts[1].profile.x)
    np.testing.assert_array_equal(cuts[0].profile.z, cuts[1].profile.z)


def test_off_bin_centre_normals_are_not_mirrored():
    """Normals off their bin centres: an opposite-side run is exactly concurrent at alpha and,
    read from the other side, at its mirror 2h − alpha. Taking the mirror moved the 92.41° and
    106.95° faces to 92.59° and 107.05°, and no join reproduced V."""
    alpha = [160.4888, 92.4103, 32.3798, 108.5235, 131.5025, 106.9505, 152.5947]
    truth = from_facets(alpha, [0.5396, 1.0286, 0.9593, 0.5623, 1.1413, 1.3526, 1.0929])
    V = visible_measure(truth, 1.0)
    faces = extract_faces(V, 1.0, (0.0, 0.0), float(V.max()))
    got = {round(f.h_deg, 1): f.alpha_deg for f in faces}
    for h, a in ((92.5, 92.4103), (107.0, 106.9505)):
        # left at the bin centre (no same-side run decides) or right — never the mirror
        assert got[h] == pytest.approx(h, abs=1e-9) or got[h] == pytest.approx(a, abs=1e-6)
        assert got[h] != pytest.approx(2 * h - a, abs=1e-3)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=10.0))
    assert np.max(np.abs(est.V_model - V)) <= 1e-6 * V.max()
    final = {round(f.h_deg, 1): f.alpha_deg for f in est.faces}
    assert final[92.5] == pytest.approx(92.4103, abs=1e-6)  # the refinement finds them
    assert final[107.0] == pytest.approx(106.9505, abs=1e-6)


def test_refinement_holds_what_exact_data_fix_and_finds_the_rest():
    """hold_known: lengths of faces seen whole and normals fixed by shadows stay exactly as
    given; a normal known only to its bin is found (to 1e-6°) from the shadows it casts."""
    from estimation.estimator import FaceEstimate
    from estimation.refine import refine_profile

    alpha = [153.192594, 47.364687, 43.923967, 128.60481, 59.397708]
    lengths = [1.232248, 1.479889, 0.862098, 1.037035, 0.521004]
    truth = from_facets(alpha, lengths)
    V = visible_measure(truth, 1.0)
    faces = [
        FaceEstimate(int(np.floor(2 * a + 0.5)), np.floor(2 * a + 0.5) / 2, a, L, 0)
        for a, L in zip(alpha, lengths, strict=True)
    ]
    for k, f in enumerate(faces):
        f.alpha_refined = k in (2, 3)  # as extract_faces finds them
        if not f.alpha_refined:
            f.alpha_deg = f.h_deg  # 153.0, 47.5 and 59.5: only their bins are known
    fit = refine_profile(V, 1.0, faces, (0.0, 0.0), uncertainty=False, hold_known=True)
    np.testing.assert_allclose(fit.alphas[2:4], alpha[2:4], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fit.lengths, lengths, rtol=0, atol=1e-12)
    assert abs(fit.alphas[1] - alpha[1]) < 1e-6  # the shadows it casts fix it
    assert np.max(np.abs(fit.V_model - V)) <= 1e-9 * V.max()


def test_noisy_section_with_few_shadows_searches_past_the_64th_join():
    """A 7-facet section with few shadows: under 1 % noise hundreds of joins satisfy its
    occluders and the right one is not among the first 64 the search meets. With the noisy
    default (512) the estimate's V is within 5 % of max V of the true one (measured 0.1–0.3 %
    with three of four noise draws, 4.6 % with the fourth; 35 % with 64 joins)."""
    from estimation.experiment import instrument_mask

    truth = from_facets(
        [106.0, 77.0, 73.5, 96.5, 88.5, 57.5, 47.0],
        [0.78198, 1.192733, 0.782349, 0.548345, 1.014313, 0.782497, 0.608105],
    )
    V = visible_measure(truth, 1.0)
    top = float(V.max())
    rng = np.random.default_rng(102)
    data = V * (1 + 0.01 * rng.standard_normal(V.shape)) + 1e-3 * top * rng.standard_normal(V.shape)
    data[~instrument_mask(1.0)] = np.nan
    est = estimate_profile(data, 1.0, EstimateOptions(time_budget_s=4.0))
    seen = np.isfinite(data)
    assert np.max(np.abs(est.V_model - V)[seen]) <= 0.05 * top


@pytest.mark.parametrize(
    "name", ["open face closed by a later left occluder", "groove with two partial walls"]
)
def test_occluders_of_partial_faces_are_reported_on_their_vertices(name):
    """A partial face's occluders were found relative to its *visible* part: in the report they
    must land on the profile's vertices (within 1e-6 of the width), wherever the join put the
    hidden part — not off the profile by the hidden length. ("Either" readings may be two
    shadows at once, at no vertex: at least the right and left ones must be on vertices.)"""
    truth = from_facets(*CASES[name])
    V = visible_measure(truth, 1.0)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=10.0))
    assert any(f.partial for f in est.faces_measured)
    verts = np.stack([est.profile.x, est.profile.z], 1)
    plain = [o for f in est.faces for o in f.occluders if o.side != "either"]
    assert plain
    gaps = [float(np.min(np.hypot(*(verts - q).T))) for q in est.occluders_abs]
    assert sum(g <= 1e-6 * est.profile.width for g in gaps) >= len(plain), gaps


@pytest.mark.parametrize(
    "index",
    [
        1366,  # the true join and three trailing fillers no light reaches: the fillers dropped
        2754,  # the right join reproduced V as found; refining it moved a normal 0.0008°
    ],
)
def test_determined_sections_whose_simplest_answer_was_passed_over_are_recovered(index):
    """Two sections of `experiment --seed 0` that the permutation oracle calls determined and
    whose V the estimator reproduced with another profile: the simplest one that reproduces V
    is the truth (fillers only when the faces alone do not reproduce V; an exact join not
    refined)."""
    from estimation.experiment import determined

    s = np.random.SeedSequence(0).generate_state(index + 1)[index]
    truth = random_section(np.random.default_rng(int(s)), 1.0)
    V = visible_measure(truth, 1.0)
    assert determined(truth, V, 1.0)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=60.0))
    got = np.stack([est.profile.x, est.profile.z], 1)
    want = np.stack([truth.x - truth.x[0], truth.z - truth.z[0]], 1)
    assert got.shape == want.shape
    assert np.max(np.abs(got - got[0] - want)) <= 1e-6 * truth.width
