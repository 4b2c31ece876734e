"""The paper's experiment (§4): random cross-sections → V → estimate → compare.

Generator (docs/experiments.md): n facets, n uniform in [n_min, n_max]; normals drawn without
replacement from the half-vector grid h = m·s/2 inside [alpha_min, alpha_max] (one facet per
normal, as the paper's method assumes, and on the grid so that a normal is knowable from its bin;
``on_grid=False`` moves each anywhere inside its bin);
lengths uniform in [0.5, 1.5]; facets joined in the drawn order from (0, 0).

Outcomes per section: *recovered* (same number of vertices, every vertex within ``vertex_tol`` of
the width after translating both to start at (0, 0)); *BRDF reproduced* (max |V_est − V| within
``brdf_tol`` of max V over the measured samples); *determined* (every facet fully visible for
some grid pair, and no other order of the true facets gives the same V within 1e-6 of max V:
an oracle that knows the true facets, independent of the estimator; :func:`determined`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from estimation._kernels import max_abs_diff
from estimation.estimator import EstimateOptions, estimate_profile
from estimation.forward import grid_directions, visible_measure
from estimation.grid import grid_angles, half_vector_bin
from estimation.profile import Profile
from estimation.visibility import both_lit, lit_boundary


@dataclass(frozen=True)
class GeneratorSettings:
    n_min: int = 3
    n_max: int = 8
    alpha_min: float = 15.0
    alpha_max: float = 165.0
    length_min: float = 0.5
    length_max: float = 1.5
    # False: normals uniform in [alpha_min, alpha_max] (still one facet a half-vector bin), so a
    # normal is not known from its bin and must come from the shadows
    on_grid: bool = True


def random_section(rng: np.random.Generator, step_deg: float, gen=GeneratorSettings()) -> Profile:
    """One random cross-section of the generator above."""
    n = int(rng.integers(gen.n_min, gen.n_max + 1))
    m_lo = int(np.ceil(2 * gen.alpha_min / step_deg))
    m_hi = int(np.floor(2 * gen.alpha_max / step_deg))
    m = rng.choice(np.arange(m_lo, m_hi + 1), size=n, replace=False)
    alpha = np.radians(m * step_deg / 2.0)
    if not gen.on_grid:
        # anywhere inside each drawn bin [h − s/4, h + s/4), kept inside [alpha_min, alpha_max]
        a = m * step_deg / 2.0 + rng.uniform(-0.25, 0.25, n) * step_deg
        alpha = np.radians(np.clip(a, gen.alpha_min, gen.alpha_max))
    L = rng.uniform(gen.length_min, gen.length_max, n)
    w = np.stack([L * np.sin(alpha), -L * np.cos(alpha)], axis=1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, axis=0)])
    return Profile(v[:, 0], v[:, 1])


def rough_section(
    rng: np.random.Generator, n: int = 80, rms_slope_deg: float = 20.0, smooth: float = 1.5
) -> Profile:
    """A rough cross-section of width 1: ``n`` facets of equal width whose slopes are white
    noise smoothed by a Gaussian of ``smooth`` facets, scaled to an rms slope of
    ``rms_slope_deg`` — a continuum of normals, more faces than the join search takes (the
    rough regime, docs/rough-regime.md)."""
    from scipy.ndimage import gaussian_filter1d

    sl = gaussian_filter1d(rng.standard_normal(n), smooth)
    sl *= np.tan(np.radians(rms_slope_deg)) / sl.std()
    x = np.linspace(0.0, 1.0, n + 1)
    return Profile(x, np.concatenate([[0.0], np.cumsum(sl * np.diff(x))]))


def ray_cast_section(
    profile: Profile,
    rng: np.random.Generator,
    samples: int = 240,
    rows: int = 6,
    relief_jitter: float = 0.003,
    step_deg: float = 1.0,
) -> np.ndarray:
    """V of ``profile`` as a measured surface gives it, through the 3-D ray caster rather than
    the flatland model: the section sampled at ``samples`` heights (a kink between two samples
    becomes a small facet of its own), ``rows`` rows whose relief is scaled by 1 + N(0,
    ``relief_jitter``) each (a little 3-D: normals move by up to ~0.2°), one width apart in y so
    that no normal leaves the plane; V3 in the plane θ = 90° per unit depth (the flatland unit),
    (G, G) [phi_i, phi_r], noise-free."""
    from estimation.forward3d import HeightField, visible_measure3d

    p = profile.normalised()
    x = np.linspace(p.x[0], p.x[-1], samples)
    z = np.interp(x, p.x, p.z)
    relief = [z * c for c in 1 + relief_jitter * rng.standard_normal(rows)]
    hf = HeightField(np.array(relief), float(x[1] - x[0]), float(p.width))
    return visible_measure3d(hf, 90.0, step_deg) / ((rows - 1) * hf.dy)


def bin_fidelity(
    G: np.ndarray,
    V: np.ndarray,
    bins: dict[int, np.ndarray],
    step_deg: float,
    min_fraction: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """How well a partly measured grid ``G`` (NaN where not measured) gives each half-vector
    bin's d(h) and V against the truth ``V`` (both (G, G) [phi_i, phi_r], sr⁻¹ or any one unit):
    for every bin of ``bins`` (m → (n, 2) grid indices along it, phi_i ascending) whose true
    d(h) = max V along it is above ``min_fraction`` of max V, (|max G − d| / d, max |G
    interpolated linearly in phi_i between the measured pairs − V| / d). Returns the two arrays
    (fractions of each bin's d). Eq. 11: d(h) is the largest V along the bin."""
    top = float(np.max(V))
    d_err, v_err = [], []
    for ij in bins.values():
        truth = V[ij[:, 0], ij[:, 1]]
        d = float(truth.max())
        got = G[ij[:, 0], ij[:, 1]]
        meas = np.isfinite(got)
        if d <= min_fraction * top or not meas.any():
            continue
        phi = (ij[:, 0] + 1) * step_deg
        d_err.append(abs(float(got[meas].max()) - d) / d)
        v_err.append(float(np.abs(np.interp(phi, phi[meas], got[meas]) - truth).max()) / d)
    return np.array(d_err), np.array(v_err)


def instrument_mask(
    step_deg: float, min_separation: float = 6.0, lo: float = 5.0, hi: float = 175.0
) -> np.ndarray:
    """Pairs a two-arm goniometer can measure: |phi_i − phi_r| >= 6°, both in [5°, 175°]."""
    phi = grid_angles(step_deg)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    return (np.abs(pi - pr) >= min_separation) & (pi >= lo) & (pi <= hi) & (pr >= lo) & (pr <= hi)


def fully_visible(profile: Profile, step_deg: float, mask: np.ndarray | None = None) -> np.ndarray:
    """Per facet: is it entirely lit and seen for some grid pair of its bin (of ``mask``'s
    pairs, a (G, G) bool grid [phi_i, phi_r], when given: the pairs an instrument measures)?"""
    phi = grid_angles(step_deg)
    c, right = lit_boundary(profile, phi)
    m = np.floor(2 * profile.alpha_deg / step_deg + 0.5 + 1e-9).astype(int)
    out = np.zeros(profile.n_facets, bool)
    g = phi.size
    for k in range(profile.n_facets):
        i = np.arange(g)
        j = m[k] - i - 2
        ok = (j >= 0) & (j < g)
        i, j = i[ok], j[ok]
        if mask is not None:
            keep = mask[i, j]
            i, j = i[keep], j[keep]
        frac = both_lit(c[i, k], right[i], c[j, k], right[j])
        out[k] = bool(np.any(frac >= 1 - 1e-9))
    return out


@dataclass
class SectionOutcome:
    n_facets: int
    recovered: bool
    reproduced: bool
    determined: bool
    residual_max: float
    seconds: float
    ambiguous: bool
    error: str = ""
    guard_fired: bool = False  # the estimator's wall-clock guard stopped it (load-dependent)


def run_section(
    profile: Profile,
    step_deg: float,
    noise=(0.0, 0.0),
    instrument=False,
    rng=None,
    vertex_tol=1e-6,
    brdf_tol=1e-6,
    time_budget_s: float = 2.0,
    normals_on_grid: bool = True,
    guard_s: float | None = None,
) -> SectionOutcome:
    """Estimate one section from its V (with the noise and gaps asked for) and compare.
    ``normals_on_grid=False`` (the off-grid generator): a section counts as determined only if
    V also pins every normal inside its bin (normals_pinned). The estimator's work budget comes
    from ``time_budget_s``; its wall-clock guard from ``guard_s`` (default
    estimation.budget.GUARD_FACTOR × the budget, so that on a loaded machine the table still
    depends on counted work only)."""
    V = visible_measure(profile, step_deg)
    top = V.max()
    data = V.copy()
    if noise != (0.0, 0.0):
        rel, ab = noise
        data = V * (1 + rel * rng.standard_normal(V.shape)) + ab * top * rng.standard_normal(
            V.shape
        )
    if instrument:
        data[~instrument_mask(step_deg)] = np.nan
    t = time.perf_counter()
    try:
        est = estimate_profile(
            data,
            step_deg,
            EstimateOptions(
                time_budget_s=time_budget_s,
                guard_s=guard_s,
                noise_rel=None if noise == (0.0, 0.0) else noise[0],
                noise_abs=None if noise == (0.0, 0.0) else noise[1] * top,
            ),
        )
    except Exception as exc:  # an estimator failure is an outcome of the experiment
        return SectionOutcome(
            profile.n_facets,
            False,
            False,
            False,
            np.inf,
            time.perf_counter() - t,
            False,
            f"{type(exc).__name__}: {exc}",
        )
    dt = time.perf_counter() - t
    truth = np.stack([profile.x - profile.x[0], profile.z - profile.z[0]], 1)
    ep = est.profile
    got = np.stack([ep.x - ep.x[0], ep.z - ep.z[0]], 1)
    recovered = got.shape == truth.shape and float(np.max(np.abs(got - truth))) <= (
        vertex_tol * profile.width
    )
    mask = np.isfinite(data)
    Vm = visible_measure(ep, step_deg)
    res = max_abs_diff(Vm, V, mask)
    reproduced = res <= brdf_tol * top
    # the determinedness oracle reads the exact V and the true facets, not the estimator's work
    is_determined = determined(profile, V, step_deg)
    if is_determined and not normals_on_grid:
        is_determined = normals_pinned(profile, V, step_deg)
    return SectionOutcome(
        profile.n_facets,
        recovered,
        reproduced,
        is_determined,
        res,
        dt,
        est.joins_reproducing > 1,
        guard_fired=est.guard_fired,
    )


def normals_pinned(
    profile: Profile, V: np.ndarray, step_deg: float, turn_deg: float = 0.05, tol: float = 1e-6
) -> bool:
    """Does V fix every facet's normal inside its bin? Turning one facet by ±``turn_deg``
    (the rest of the chain following) must change V by more than ``tol`` of max V. A facet that
    is fully lit and casts and receives no shadow that depends on its angle leaves V unchanged,
    so its normal is anywhere in its bin as far as V can tell."""
    top = float(V.max())
    vec = np.stack([profile.dx, profile.dz], 1)
    bins = half_vector_bin(profile.alpha_deg, step_deg)
    for k in range(profile.n_facets):
        changed = False
        for sign in (1.0, -1.0):
            t = np.radians(sign * turn_deg)
            c, s_ = np.cos(t), np.sin(t)
            w = vec.copy()
            w[k] = [c * vec[k, 0] + s_ * vec[k, 1], -s_ * vec[k, 0] + c * vec[k, 1]]
            a_new = np.degrees(np.arctan2(w[k, 0], -w[k, 1]))
            if half_vector_bin(np.array([a_new]), step_deg)[0] != bins[k]:
                continue  # that way the normal leaves its bin: V changes for another reason
            start = np.array([profile.x[0], profile.z[0]])
            v = np.vstack([start, start + np.cumsum(w, 0)])
            Vt = visible_measure(Profile(v[:, 0], v[:, 1]), step_deg)
            if float(np.max(np.abs(Vt - V))) > tol * top:
                changed = True
                break
        if not changed:
            return False
    return True


def other_order_matches(
    profile: Profile,
    V: np.ndarray,
    step_deg: float,
    tol: float = 1e-6,
    max_nodes: int = 50_000_000,
    mask: np.ndarray | None = None,
) -> bool:
    """Does an order of ``profile``'s facets other than its own (a different profile: identical
    facets swapped give the same one) give a V within ``tol`` of max V of ``V`` at every grid
    sample (every sample of ``mask``, a (G, G) bool grid, when given; max V over those too)?
    Samples outside ``mask`` (and NaN samples of ``V``) constrain nothing: the search's every
    comparison with a NaN is false, so neither prunes a branch nor rejects an order. Every
    permutation is searched (estimation._oracle: a depth-first search from the left, cut where
    a prefix already fixes V wrongly on the samples with both angles past 90°), each complete
    order checked with the forward model. Raises RuntimeError if the search
    exceeds ``max_nodes`` (never seen for 8 facets)."""
    return other_order(profile, V, step_deg, tol, max_nodes, mask) is not None


def other_order(
    profile: Profile,
    V: np.ndarray,
    step_deg: float,
    tol: float = 1e-6,
    max_nodes: int = 50_000_000,
    mask: np.ndarray | None = None,
) -> Profile | None:
    """The profile of the other order :func:`other_order_matches` finds (from ``profile``'s
    first vertex), or None when there is none."""
    from estimation._oracle import prefix_samples, search_other_order

    V = np.array(V, dtype=float)
    if mask is not None:
        V[~np.asarray(mask, bool)] = np.nan
    top = float(np.nanmax(V)) if np.isfinite(V).any() else 0.0
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    r0 = int(np.argmax(past)) if past.any() else sin_phi.size
    m = half_vector_bin(profile.alpha_deg, step_deg)
    slot, total, off, si, sj, st, need = prefix_samples(m, V, r0)
    w = np.ascontiguousarray(np.stack([profile.dx, profile.dz], 1))
    order = np.zeros(w.shape[0], np.int64)
    found, nodes, _ = search_other_order(
        w,
        slot,
        total,
        off,
        si,
        sj,
        st,
        need,
        np.ascontiguousarray(V, dtype=float),
        float(tol * top),
        sin_phi,
        cos_phi,
        past,
        float(step_deg),
        r0,
        int(max_nodes),
        order,
    )
    if not found and nodes > max_nodes:
        raise RuntimeError(f"the determinedness search passed {max_nodes} nodes")
    if not found:
        return None
    v = np.vstack(
        [[profile.x[0], profile.z[0]], [profile.x[0], profile.z[0]] + np.cumsum(w[order], 0)]
    )
    return Profile(v[:, 0], v[:, 1])


def determined(
    profile: Profile,
    V: np.ndarray,
    step_deg: float,
    tol: float = 1e-6,
    mask: np.ndarray | None = None,
) -> bool:
    """Is the section determined by its V (the exact one, ``visible_measure(profile)``)? Every
    facet fully lit and seen for some grid pair (:func:`fully_visible`), and no other order of
    its facets gives the same V within ``tol`` of max V (:func:`other_order_matches`). The
    oracle knows the true facets and uses only the forward model, none of the estimator.

    ``mask`` (a (G, G) bool grid [phi_i, phi_r], e.g. :func:`instrument_mask`): determined by
    the V of those pairs only — a facet must be fully visible at one of them, and another order
    need only match there. Without it, NaN samples of ``V`` are treated as unmeasured too (the
    grid's max over the finite samples); ``mask=None`` and a finite V is the whole grid."""
    V = np.asarray(V, dtype=float)
    if mask is None and not np.isfinite(V).all():
        mask = np.isfinite(V)
    if not bool(fully_visible(profile, step_deg, mask).all()):
        return False
    return not other_order_matches(profile, V, step_deg, tol, mask=mask)


def closest_other_order_chi2(
    profile: Profile,
    step_deg: float,
    noise_rel: float,
    floor_rel: float,
    mask: np.ndarray | None = None,
) -> float:
    """The smallest χ² by which the samples of ``mask`` tell ``profile``'s own V from the V of
    any other order of its facets (a different profile; inf for one facet): Σ ((V_o − V) / σ)²
    with σ = √((noise_rel·V)² + (floor_rel·max V)²), V the true (exact) one
    (:func:`estimation.stages.common.chi_square`). Brute force over
    every permutation through the forward model (8 facets: 40,320 profiles, a few seconds), so
    it is a reference for the noise, not a search: the oracle of the adaptive benchmark's
    "decided at the noise" class (χ² ≥ 9: the data tell every other order apart by 3 σ). It
    knows the truth and uses none of the estimator."""
    from itertools import permutations

    from estimation.stages.common import chi_square

    V = visible_measure(profile, step_deg)
    m = np.ones(V.shape, bool) if mask is None else np.asarray(mask, bool)
    noise = (floor_rel * float(np.max(V[m], initial=0.0)), noise_rel)
    w = np.stack([profile.dx, profile.dz], 1)
    own = np.concatenate([[[0.0, 0.0]], np.cumsum(w, 0)])
    scale = float(np.abs(w).sum())
    best = np.inf
    for perm in permutations(range(w.shape[0])):
        verts = np.concatenate([[[0.0, 0.0]], np.cumsum(w[list(perm)], 0)])
        if np.abs(verts - own).max() <= 1e-12 * scale:
            continue  # the same profile (identical facets swapped, or the order itself)
        Vo = visible_measure(Profile(verts[:, 0], verts[:, 1]), step_deg)
        best = min(best, chi_square(Vo, V, m, noise))
    return best


def section_job(job: tuple) -> SectionOutcome:
    """One section of the experiment from its job ``(seed, step_deg, noise, instrument,
    generator settings, time budget s)``: the section drawn from its own seed, estimated and
    compared (:func:`run_section`). The unit of work of ``microbrdf experiment``, local or on a
    Dask cluster, so both give the same outcome for the same job."""
    seed, step, noise, instrument, gen, budget = job
    rng = np.random.default_rng(seed)
    profile = random_section(rng, step, gen)
    exact = noise == (0.0, 0.0)
    return run_section(
        profile,
        step,
        noise,
        instrument,
        rng,
        vertex_tol=1e-6 if exact else 0.02,
        brdf_tol=1e-6 if exact else 0.05,
        time_budget_s=budget,
        normals_on_grid=gen.on_grid,
    )
