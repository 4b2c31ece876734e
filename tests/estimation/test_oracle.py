"""The experiment's determinedness oracle against brute force over every order of the facets."""

import itertools

import numpy as np
import pytest

from estimation.experiment import (
    GeneratorSettings,
    closest_other_order_chi2,
    determined,
    fully_visible,
    instrument_mask,
    other_order,
    other_order_matches,
    random_section,
)
from estimation.forward import visible_measure
from estimation.profile import Profile


def _brute(profile: Profile, V: np.ndarray, tol: float = 1e-6, mask=None) -> bool:
    """Some other order of the facets (a different profile) gives V within tol of max V,
    every permutation through the ordinary forward model (compared on ``mask``'s pairs only,
    max V over them, when given)."""
    if mask is None:
        mask = np.ones(V.shape, bool)
    top = V[mask].max()
    w = np.stack([profile.dx, profile.dz], 1)
    n = len(w)
    for perm in itertools.permutations(range(n)):
        if all((w[perm[t]] == w[t]).all() for t in range(n)):
            continue  # the same profile (identical facets swapped, or no change)
        v = np.vstack([[0.0, 0.0], np.cumsum(w[list(perm)], 0)])
        Vp = visible_measure(Profile(v[:, 0], v[:, 1]), 1.0)
        if np.max(np.abs(Vp - V)[mask]) <= tol * top:
            return True
    return False


@pytest.mark.parametrize("on_grid", [True, False])
def test_oracle_agrees_with_brute_force_over_all_permutations(on_grid):
    rng = np.random.default_rng(11 if on_grid else 12)
    gen = GeneratorSettings(n_min=3, n_max=7, on_grid=on_grid)
    answers = []
    for _ in range(30):
        p = random_section(rng, 1.0, gen)
        V = visible_measure(p, 1.0)
        got = other_order_matches(p, V, 1.0)
        assert got == _brute(p, V), (p.alpha_deg, p.lengths)
        answers.append(got)
    # both answers occur: the test exercises the pruning and the matches
    assert 3 <= sum(answers) <= 27


def test_identical_facets_swapped_are_the_same_profile():
    """Two equal facets: swapping them is no other profile; a zigzag of distinct facets whose
    swap changes nothing lit would be one."""
    a = np.radians([60.0, 60.0, 130.0])
    L = np.array([1.0, 1.0, 1.3])
    w = np.stack([L * np.sin(a), -L * np.cos(a)], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    p = Profile(v[:, 0], v[:, 1])
    V = visible_measure(p, 1.0)
    assert other_order_matches(p, V, 1.0) == _brute(p, V)


def test_determined_needs_every_facet_fully_visible():
    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for _ in range(40):
        p = random_section(rng, 1.0)
        V = visible_measure(p, 1.0)
        d = determined(p, V, 1.0)
        if d:
            assert fully_visible(p, 1.0).all()
            assert not other_order_matches(p, V, 1.0)
        seen[d] += 1
    assert seen[True] >= 5 and seen[False] >= 5


def test_masked_oracle_agrees_with_brute_force_on_the_instruments_pairs():
    """determined(..., mask=instrument_mask): another order need only match V at the pairs a
    two-arm goniometer reaches, and a facet must be fully visible at one of them; the compiled
    search against every permutation compared on those pairs only. Passing V with NaN outside
    the mask is the same question."""
    mask = instrument_mask(1.0)
    rng = np.random.default_rng(21)
    gen = GeneratorSettings(n_min=3, n_max=7)
    masked, full, nan_same = [], [], []
    for _ in range(30):
        p = random_section(rng, 1.0, gen)
        V = visible_measure(p, 1.0)
        got = other_order_matches(p, V, 1.0, mask=mask)
        assert got == _brute(p, V, mask=mask), (p.alpha_deg, p.lengths)
        q = other_order(p, V, 1.0, mask=mask)
        assert (q is not None) == got
        if q is not None:  # the order found: another profile, the same V on the mask
            assert q.x.shape == p.x.shape and not np.allclose(q.z, p.z)
            assert np.abs(visible_measure(q, 1.0) - V)[mask].max() <= 1e-6 * V[mask].max()
        masked.append(got)
        full.append(other_order_matches(p, V, 1.0))
        Vn = np.where(mask, V, np.nan)
        d = determined(p, V, 1.0, mask=mask)
        nan_same.append(d == determined(p, Vn, 1.0))
        vis = fully_visible(p, 1.0, mask)
        assert (vis <= fully_visible(p, 1.0)).all()  # fewer pairs: never more visible
        if d:
            assert vis.all() and not got
    assert all(nan_same)
    # fewer pairs can only admit more orders, and here they do for some sections
    assert all(m or not f for m, f in zip(masked, full, strict=True))
    assert sum(masked) > sum(full) and sum(masked) <= 27


def test_noise_oracle_chi2_is_bounded_by_the_max_abs_oracle():
    """closest_other_order_chi2 against the max-abs oracle on the instrument's pairs: no other
    order within t of max V at every pair forces χ² ≥ t² / (rel² + floor²) (one pair alone is
    that far, at σ ≤ √(rel² + floor²)·max V); some order within t everywhere bounds it by
    N·t² / floor² (σ ≥ floor·max V at each of the N pairs)."""
    rel, floor, t = 0.01, 1e-4, 0.02
    mask = instrument_mask(1.0)
    n_pairs = int(mask.sum())
    gen = GeneratorSettings(n_min=3, n_max=5)
    seen = {True: 0, False: 0}
    for seed in range(40):
        prof = random_section(np.random.default_rng(seed), 1.0, gen)
        V = visible_measure(prof, 1.0)
        chi2 = closest_other_order_chi2(prof, 1.0, rel, floor, mask=mask)
        near = other_order_matches(prof, V, 1.0, tol=t, mask=mask)
        seen[near] += 1
        if near:
            assert chi2 <= n_pairs * t**2 / floor**2
        else:
            assert chi2 >= t**2 / (rel**2 + floor**2) * (1 - 1e-9)
        if other_order_matches(prof, V, 1.0, tol=1e-9, mask=mask):
            assert chi2 <= n_pairs * 1e-18 / floor**2 + 1e-6  # the same V: no χ² at all
    assert seen[True] and seen[False]  # both branches were tested
