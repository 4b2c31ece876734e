"""The forward model against an independent ray caster, invariants and closed forms."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimation.forward import eq8_parts, normal_distribution, visible_measure, visible_measure_at
from estimation.grid import grid_angles
from estimation.profile import Profile
from estimation.visibility import lit_boundary, lit_fraction
from tests.reference.raycast import brute_force_V


@st.composite
def profiles(draw, max_facets=7):
    n = draw(st.integers(1, max_facets))
    dx = draw(st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n))
    z = draw(st.lists(st.floats(-1.0, 1.0), min_size=n + 1, max_size=n + 1))
    return Profile(np.concatenate([[0.0], np.cumsum(dx)]), np.array(z))


@given(profiles(), st.data())
def test_matches_brute_force_ray_caster(profile, data):
    step = 5.0
    V = visible_measure(profile, step)
    phi = grid_angles(step)
    # test every nonzero sample of a few rows plus some zero ones
    rows = data.draw(st.lists(st.integers(0, phi.size - 1), min_size=2, max_size=4, unique=True))
    for i in rows:
        for j in range(phi.size):
            ref, bound = brute_force_V(profile.x, profile.z, phi[i], phi[j], step, samples=300)
            assert abs(V[i, j] - ref) <= bound + 1e-12, (phi[i], phi[j], V[i, j], ref)


@given(profiles())
def test_reciprocity_bounds_and_eq8(profile):
    P = eq8_parts(profile, 2.0)
    assert np.allclose(P.V, P.V.T, atol=1e-12)
    assert (P.V >= -1e-15).all()
    assert (P.V <= P.d + 1e-12).all()
    for part in (P.dm_i, P.dm_r, P.dc):
        assert (part >= -1e-12).all() and (part <= P.d + 1e-12).all()
    assert np.allclose(P.dm_i, P.dm_r.T, atol=1e-12)
    assert np.max(np.abs(P.V - (P.d - P.dm_i - P.dm_r + P.dc))) < 1e-12


@given(profiles())
def test_each_facet_lands_in_one_bin_per_phi_i(profile):
    step = 3.0
    d = eq8_parts(profile, step).d
    phi = grid_angles(step)
    alpha = profile.alpha_deg
    L = profile.lengths
    for i, pi in enumerate(phi):
        reach = (2 * alpha - pi > step / 2) & (2 * alpha - pi < 180 - step / 2)
        assert d[i].sum() == pytest.approx(L[reach].sum(), abs=1e-12)


def test_flat_profile_sees_everything_in_its_bin():
    p = Profile([0.0, 2.5], [1.0, 1.0])
    V = visible_measure(p, 1.0)
    phi = grid_angles(1.0)
    i, j = np.nonzero(V)
    assert np.all(phi[i] + phi[j] == 180)
    assert np.allclose(V[i, j], 2.5)
    assert len(i) == phi.size  # every phi_i has its mirror partner 180 - phi_i


def test_symmetric_v_groove_closed_form_shadowing():
    # Walls from (0,0) to (1,-1) and (1,-1) to (2,0): the left wall (alpha 45°) lit from phi < 90°
    # is shadowed by the vertex (2, 0); the lit part is t <= 2 tan(phi) / (1 + tan(phi)).
    p = Profile([0.0, 1.0, 2.0], [0.0, -1.0, 0.0])
    step = 2.0
    V = visible_measure(p, step)
    phi = grid_angles(step)
    for i, pi in enumerate(phi):
        pr = 90.0 - pi
        if pr <= 0:
            continue
        j = int(round(pr / step)) - 1

        def lit(a):
            return min(1.0, 2 * np.tan(np.radians(a)) / (1 + np.tan(np.radians(a))))

        expected = np.sqrt(2) * min(lit(pi), lit(pr))
        assert V[i, j] == pytest.approx(expected, rel=1e-12, abs=1e-14)


def test_lit_fraction_of_groove_wall_from_both_sides():
    p = Profile([0.0, 1.0, 2.0], [0.0, -1.0, 0.0])
    c, right = lit_boundary(p, [30.0, 150.0])
    f = lit_fraction(c, right)
    t = 2 * np.tan(np.radians(30)) / (1 + np.tan(np.radians(30)))
    assert f[0, 0] == pytest.approx(t) and f[0, 1] == 0.0  # right wall faces away at 30°
    assert f[1, 1] == pytest.approx(t) and f[1, 0] == 0.0  # mirror image at 150°


def test_periodic_profile_equals_middle_of_long_repetition():
    x = np.array([0.0, 0.3, 0.7, 1.0])
    z = np.array([0.0, 0.4, -0.3, 0.0])
    periodic = Profile(x, z, periodic=True)
    reps = 41
    xl = np.concatenate([x[:-1] + m for m in range(reps)] + [[reps]])
    zl = np.concatenate([z[:-1] for _ in range(reps)] + [[0.0]])
    long = Profile(xl, zl)
    step = 3.0
    phi = grid_angles(step)
    # per-facet visibility of the middle period equals the periodic model's
    cp, rp = lit_boundary(periodic, phi)
    cl, rl = lit_boundary(long, phi)
    mid = (reps // 2) * 3
    assert np.allclose(lit_fraction(cp, rp), lit_fraction(cl, rl)[:, mid : mid + 3], atol=1e-12)
    # and V of the long one, away from grazing, is reps times the periodic V
    Vp = visible_measure(periodic, step)
    Vl = visible_measure(long, step)
    keep = (phi >= 20) & (phi <= 160)
    sel = np.ix_(keep, keep)
    assert np.allclose(Vl[sel] / reps, Vp[sel], atol=0.06 * Vp.max())


def test_periodic_matches_brute_force():
    p = Profile([0.0, 0.3, 0.7, 1.0], [0.0, 0.4, -0.3, 0.0], periodic=True)
    step = 6.0
    V = visible_measure(p, step)
    phi = grid_angles(step)
    for i in (2, 7, 20):
        for j in range(phi.size):
            ref, bound = brute_force_V(p.x, p.z, phi[i], phi[j], step, samples=200, periodic=True)
            assert abs(V[i, j] - ref) <= bound + 1e-12


def test_visible_measure_at_equals_grid():
    p = Profile([0, 0.5, 1.1, 1.4, 2.0], [0, 0.3, -0.2, 0.4, 0.1])
    step = 2.0
    V = visible_measure(p, step)
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    assert np.allclose(visible_measure_at(p, pi, pr, step), V, atol=1e-12)


def test_normal_distribution_is_max_bound_and_total_length():
    p = Profile([0, 0.5, 1.1, 1.4, 2.0], [0, 0.3, -0.2, 0.4, 0.1])
    h, d = normal_distribution(p, 1.0)
    assert d.sum() == pytest.approx(p.lengths.sum())
    V = visible_measure(p, 1.0)
    phi = grid_angles(1.0)
    hsum = phi[:, None] + phi[None, :]  # 2h
    for m, dh in enumerate(d):
        on = np.isclose(hsum, 2 * h[m])
        if on.any():
            assert V[on].max() <= dh + 1e-12


@given(profile=profiles(), periodic=st.booleans())
def test_compiled_lit_boundaries_equal_the_numpy_horizon(profile, periodic):
    """The grid forward model's compiled boundaries (estimation._kernels.lit_boundaries) are the
    same numbers as estimation.visibility.lit_boundary, bit for bit: the same arithmetic."""
    from estimation.forward import grid_boundaries

    if periodic:
        z = profile.z.copy()
        z[-1] = z[0]
        profile = Profile(profile.x, z, periodic=True)
    phi = grid_angles(2.0)
    c, _ = lit_boundary(profile, phi)
    np.testing.assert_array_equal(grid_boundaries(profile, phi), c.T)
