"""The rough regime: a cross-section for a BRDF whose normal distribution is a continuum.

When d(h) occupies tens to hundreds of half-vector bins (a real, rough surface), a join of one
facet per bin over all bins is the wrong tool: there are too many faces for any search, the
maxima of eq. 11 are biased low where no measured pair sees a facet unshadowed, and a handful of
incidence angles gives few grazing lines. Instead (docs/rough-regime.md):

1. **Initial d(h)**: the maximum of the floor-free data, mapped to V, over each half-vector bin
   (eq. 11), zero where it is not above the noise.
2. **A profile with that slope distribution**: each occupied bin becomes pieces of one normal
   (about ``target_facets`` in all), ordered by rank-matching to a reference random process: a
   stationary one of correlation length ℓ (in facets; the slopes of Gaussian-smoothed white
   noise) or a random walk (i.i.d. slopes). The order sets the heights and so the shadowing.
3. **The shadowing accounted for, with the exact forward model in the loop**: a fixed point on
   the per-bin lengths. Each iteration computes the profile's exact V, fits one global scale
   and a Lambertian floor (non-negative least squares), and multiplies each bin's length by the
   ratio of data to model in that bin (a weighted least-squares ratio over all incidences). A
   bin whose facets are partly shadowed at every measured pair thus gets the length that its
   shadowed reading needs, which the plain maximum underestimates.
4. **The order chosen by the data**: every (process, ℓ, seed) candidate runs the fixed point;
   the one with the smallest misfit is kept.

The misfit is noise-weighted over the whole slice, Σ (model − data)²/σ² over every measured
sample (:func:`sample_weights`; exact data, with no noise to weigh by: each incidence's
‖model − data‖²/‖data‖²): the lobe, the wings and the floor count by what the data know of
them. (It was the sum over incidences of ‖model − data‖²/‖data‖² for noisy data too, which the
lobe's few bright samples decide: the wings and the floor were
then what was left over — off-lobe rms of ln(model/data) 0.43–0.50 on a GGX and a two-scale
slice against 0.13 and 0.06 now, docs/benchmarks.md.)

All work is counted (estimation.budget): the same input gives the same output on any machine.
Angles in degrees; the profile has unit width; ``scale`` is the factor between the data and
the unit-width profile's quantity (1 for a calibrated BRDF; the profile's width for V).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.ndimage import gaussian_filter1d

from estimation import budget as work
from estimation import linalg
from estimation._kernels import lit_boundaries
from estimation.errors import InputError
from estimation.forward import grid_directions, visible_measure
from estimation.profile import Profile
from estimation.quantities import lambert_shape, quantity_factor
from estimation.response import apply_response
from estimation.slope_law import profile_slope_law

#: Damping of the fixed point: each bin's length is multiplied by (data/model)^RATE_EXP.
RATE_EXP = 0.8
#: Start the observed bins beyond the supported core on the tails' law (extrapolated_tails)
TAILS_INTO_NOISE = True
#: Ridge of the per-facet polish, relative to the bin's column norms (a trust region).
POLISH_RIDGE = 0.1


@dataclass(frozen=True)
class RoughOptions:
    """Knobs of the rough regime. Counts, not seconds: the result is the same everywhere."""

    max_facets: int = 2000
    target_facets: int = 1900
    #: reference processes: ("stationary", ℓ in facets) or ("walk", 0)
    processes: tuple[tuple[str, float], ...] = (
        ("stationary", 2.0),
        ("stationary", 3.0),
        ("stationary", 4.0),
        ("stationary", 6.0),
        ("stationary", 8.0),
        ("walk", 0.0),
    )
    seeds: tuple[int, ...] = (0, 1)
    iterations: int = 30
    #: a bin is occupied when its best sample is this many σ above the noise
    occupied_sigma: float = 4.0
    fit_diffuse: bool = True
    polish_iterations: int = 8
    swap_proposals: int = 2500
    swap_reach: int = 40
    #: the share of the estimate's work budget this regime may use (the rest is kept for an
    #: alternative the caller tries after it)
    work_share: float = 1.0
    #: the instrument's angular response on the grid (estimation.response.response_weights):
    #: the model is convolved with it along φr before it meets the data; (1.0,) = none
    response: tuple[float, ...] = (1.0,)


@dataclass
class RoughFit:
    """The rough regime's result."""

    profile: Profile  # unit width, first vertex at (0, 0)
    scale: float  # data ≈ scale · quantity(profile) + diffuse · lambert
    diffuse: float  # Lambertian albedo of the non-facet part
    model: np.ndarray  # (G, G) model of the data, in the data's quantity
    misfit: float  # Σ w (model − data)², w = 1/σ² (sample_weights)
    process: tuple[str, float]
    seed: int
    iterations: int
    occupied_bins: int
    observed_h_deg: tuple[float, float]  # range of half vectors the data holds
    candidates: list[dict] = field(default_factory=list)
    structure: object = None  # the chosen candidate's facets (rough._Structure)
    lengths: np.ndarray | None = None  # its facet lengths (profile order)
    polished: bool = False
    pruned: int = 0  # facets whose bins never rise above the noise
    swaps: int = 0  # accepted swaps of the order search


def half_vector_index(g: int) -> np.ndarray:
    """(G, G) half-vector bin index m = i + j + 2 (h = m·s/2) of each grid cell."""
    i = np.arange(g)
    return i[:, None] + i[None, :] + 2


def initial_lengths(
    v: np.ndarray, mask: np.ndarray, sigma_v: np.ndarray, k_sigma: float, rel_floor: float = 1e-4
):
    """Eq. 11 on V-like data ``v`` (NaN-free where ``mask``): the per-bin maximum, zero where the
    bin's best sample is not ``k_sigma`` noise σ above zero or below ``rel_floor`` of the largest.
    Returns d indexed by m (size 2G+2)."""
    g = v.shape[0]
    m = half_vector_index(g)[mask]
    vals = v[mask]
    snr = vals / np.maximum(sigma_v[mask], 1e-300)
    d = np.zeros(2 * g + 2)
    best = np.full(2 * g + 2, -np.inf)
    np.maximum.at(d, m, np.maximum(vals, 0.0))
    np.maximum.at(best, m, snr)
    d[best < k_sigma] = 0.0
    top = d.max(initial=0.0)
    d[d < rel_floor * top] = 0.0
    return d


def extrapolated_tails(
    d: np.ndarray,
    observed: np.ndarray,
    step_deg: float,
    max_zenith: float = 80.0,
    fill: np.ndarray | None = None,
) -> np.ndarray:
    """Lengths for the half-vector bins the data do not hold (beyond the observed range, up to
    ``max_zenith`` degrees from the vertical): the steep facets that a few incidence angles never
    show still cast shadows. The slope density P2(p) (length per bin ℓ(θh) = P2(tan θh)·Δh /
    cos³θh) is fitted on the outer half of the observed bins by a Gaussian,
    log P2 = c − p²/(2σ²), and by a heavy-tailed (Student/GGX-like) law,
    log P2 = c − β·log(1 + p²/a²); the better fit is extended. Returns an array like ``d``,
    non-zero only in the extrapolated bins."""
    out = np.zeros_like(d)
    m = np.arange(d.size)
    th = np.radians(m * step_deg / 2.0 - 90.0)
    occ = d > 0
    if occ.sum() < 6:
        return out
    p = np.tan(th[occ])
    y = np.log(d[occ] * np.cos(th[occ]) ** 3)
    outer = np.abs(p) >= np.median(np.abs(p))
    po, yo = p[outer], y[outer]
    if po.size < 3:
        return out
    fits = []
    A = np.stack([np.ones(po.size), -0.5 * po**2], 1)
    coef = linalg.lstsq(A, yo)[0]
    if coef[1] > 0:
        res = float(np.sum((linalg.matmul(A, coef) - yo) ** 2))
        fits.append((res, lambda q, c=coef: c[0] - 0.5 * c[1] * q**2))
    for a in np.geomspace(0.01, 2.0, 30):
        A = np.stack([np.ones(po.size), -np.log1p((po / a) ** 2)], 1)
        coef = linalg.lstsq(A, yo)[0]
        if coef[1] > 0.5:  # a density that integrates
            res = float(np.sum((linalg.matmul(A, coef) - yo) ** 2))
            fits.append((res, lambda q, c=coef, a=a: c[0] - c[1] * np.log1p((q / a) ** 2)))
    if not fits:
        return out
    law = min(fits, key=lambda f: f[0])[1]
    lo, hi = observed.min(), observed.max()
    # a side is extended only where the data are cut off there: the last observed bins still
    # hold a share of the peak (a lobe that decays inside the range needs no tail)
    edge = 1e-3 * d.max()
    cut_lo = float(np.max(d[lo : lo + 4])) > edge
    cut_hi = float(np.max(d[max(hi - 3, 0) : hi + 1])) > edge
    ext = (cut_lo & (m < lo)) | (cut_hi & (m > hi))
    if fill is not None:
        ext = ext | fill
    ext = ext & (np.abs(np.degrees(th)) <= max_zenith)
    val = np.exp(law(np.tan(th[ext]))) / np.cos(th[ext]) ** 3
    val[val < 1e-4 * d.max()] = 0.0
    out[ext] = val
    return out


def _reference_slopes(n: int, process: tuple[str, float], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kind, ell = process[0], process[1]
    if kind == "walk":
        return rng.standard_normal(n)
    if kind == "mix":  # a stationary part and a random-walk part of relative weight process[2]
        st = _reference_slopes(n, ("stationary", ell), seed)
        iid = np.random.default_rng(seed + 1000).standard_normal(n)
        return st / np.std(st) + process[2] * iid
    xi = rng.standard_normal(n + 1 + 8 * int(np.ceil(ell)))
    z = gaussian_filter1d(xi, ell, mode="wrap") if ell > 0 else xi
    lo = 4 * int(np.ceil(ell))
    return np.diff(z[lo : lo + n + 1])


@dataclass(frozen=True)
class _Structure:
    """The facets of a candidate in profile order: their bins, normals and share of their
    bin's length."""

    bins: np.ndarray  # (N,) half-vector bin m of each facet
    sin_a: np.ndarray
    cos_a: np.ndarray
    share: np.ndarray  # fraction of its bin's length


def build_structure(d, step_deg, n_target, max_facets, process, seed) -> _Structure:
    """Pieces of the occupied bins of ``d`` ordered by rank-matching to a reference process."""
    m_all = np.flatnonzero(d > 0)
    alpha_c = m_all * step_deg / 2.0
    w = d[m_all] * np.sin(np.radians(alpha_c))
    if m_all.size > max_facets:
        # more occupied bins than facets allowed: the bins of least width go
        keep = np.sort(np.argsort(-w, kind="stable")[:max_facets])
        m_all, alpha_c, w = m_all[keep], alpha_c[keep], w[keep]
    w = w / w.sum()
    room = max(max_facets - m_all.size, m_all.size)
    n_goal = min(n_target, room)
    k = np.maximum(1, np.rint(w * n_goal)).astype(int)
    while k.sum() > max_facets and k.max() > 1:
        k = np.maximum(1, np.floor(k * (max_facets / k.sum()))).astype(int)
    bins = np.repeat(m_all, k)
    # pieces of a bin spread evenly inside it: alpha in [h − s/4, h + s/4)
    j = np.concatenate([np.arange(kk) for kk in k])
    kk = np.repeat(k, k)
    alpha = bins * step_deg / 2.0 + step_deg / 4.0 * ((2 * j + 1) / kk - 1.0)
    share = 1.0 / kk
    slope = -1.0 / np.tan(np.radians(alpha))  # dz/dx
    ref = _reference_slopes(bins.size, process, seed)
    pos = np.argsort(ref, kind="stable")
    by_slope = np.argsort(slope, kind="stable")
    order = np.empty(bins.size, dtype=np.int64)
    order[pos] = by_slope
    a = np.radians(alpha[order])
    return _Structure(bins[order], np.sin(a), np.cos(a), share[order])


def structure_profile(st: _Structure, lengths_by_bin: np.ndarray) -> Profile:
    """The unit-width profile of the structure with per-bin total lengths ``lengths_by_bin``."""
    return facets_profile(st, lengths_by_bin[st.bins] * st.share)


def facets_profile(st: _Structure, L: np.ndarray) -> Profile:
    """The unit-width profile of the structure with facet lengths ``L`` (profile order)."""
    dx = L * st.sin_a
    dz = -L * st.cos_a
    W = float(dx.sum())
    x = np.concatenate(([0.0], np.cumsum(dx))) / W
    z = np.concatenate(([0.0], np.cumsum(dz))) / W
    return Profile(x, z)


def out_of_plane_gain(prof: Profile, quantity: str, g: int, step_deg: float):
    """(G, G) factor of the brdf3d map from unit rms slope to the profile's slope law
    (√(2π)·R(tan θh) per cell, estimation.slope_law; 1/σ for the Gaussian law); 1 for the other
    quantities. K0 is computed with σ = 1, so K = K0 · gain."""
    if quantity != "brdf3d":
        return 1.0
    law = profile_slope_law(prof)
    work.charge(work.MISFIT_CELL_UNITS * g * g)  # the law's fit and the per-cell gather
    p, cells = _bin_slopes(g, float(step_deg))
    return law.gain(p)[cells]


@lru_cache(maxsize=8)
def _bin_slopes(g: int, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """tan θh of each half-vector bin m (h = m·s/2; 0 outside (0°, 180°)) and the (G, G) bin
    index of each grid cell: the same for every evaluation of one estimate."""
    h = np.radians(np.arange(2 * g + 2) * step_deg / 2.0)
    with np.errstate(divide="ignore"):
        p = np.where((h > 0) & (h < np.pi), -np.cos(h) / np.sin(h), 0.0)
    return p, half_vector_index(g)


def _model(
    prof: Profile, step_deg, K0, quantity, mask, lam, yz, w, fit_diffuse: bool, response=(1.0,)
):
    """The profile's exact quantity on the measured cells with the scale and the floor fitted:
    (misfit, scale, albedo, model, K·V). ``K0`` is the quantity factor for unit width (σ = 1);
    ``response``: the instrument's angular response the facets' part is seen through
    (estimation.response; the Lambertian floor is smooth and passes unchanged)."""
    Vp = visible_measure(prof, step_deg)
    work.charge(work.MISFIT_CELL_UNITS * Vp.size)
    K = K0 * out_of_plane_gain(prof, quantity, K0.shape[0], step_deg)
    A = np.where(mask, apply_response(K * Vp, response), 0.0)
    c, rho = fit_scale_diffuse(A[mask], lam[mask], yz[mask], w[mask], fit_diffuse)
    model = c * A + rho * lam
    return float(np.sum(w * (model - yz) ** 2)), c, rho, model, A


def fit_scale_diffuse(A, lam, y, w, fit_diffuse: bool) -> tuple[float, float]:
    """min Σ w (c·A + ρ·lam − y)² over c ≥ 0, ρ ≥ 0 (2-parameter NNLS, closed form)."""
    aa, ll, al = float(np.sum(w * A * A)), float(np.sum(w * lam * lam)), float(np.sum(w * A * lam))
    ay, ly = float(np.sum(w * A * y)), float(np.sum(w * lam * y))
    if fit_diffuse:
        det = aa * ll - al * al
        if det > 1e-300 * max(aa * ll, 1e-300):
            c = (ay * ll - ly * al) / det
            rho = (aa * ly - al * ay) / det
            if c >= 0 and rho >= 0:
                return c, rho
        rho_only = max(ly / ll, 0.0) if ll > 0 else 0.0
        c_only = max(ay / aa, 0.0) if aa > 0 else 0.0
        # the better of the two edges of the feasible quadrant
        r1 = np.sum(w * (c_only * A - y) ** 2)
        r2 = np.sum(w * (rho_only * lam - y) ** 2)
        return (c_only, 0.0) if r1 <= r2 else (0.0, rho_only)
    return (max(ay / aa, 0.0) if aa > 0 else 0.0), 0.0


def sample_weights(y: np.ndarray, mask: np.ndarray, sigma: np.ndarray | None) -> np.ndarray:
    """Per-sample weight of the misfit: 1/σ² with σ the noise model's (absolute and relative
    parts, at least 1e-6 of the largest value). Exact data have no noise to weigh by: each
    incidence then counts alike, 1/‖data of its row‖² (a relative 1 % in its place gave the
    many exact zeros of a simulated grid σ = 1e-6 of the top, and the stylus profile's estimate
    went from 6.0 % to 28 %)."""
    y0 = np.where(mask, y, 0.0)
    if sigma is None or not np.any(np.where(mask, sigma, 0.0) > 0):
        norm2 = np.sum(y0 * y0, axis=1)
        w_row = np.where(norm2 > 0, 1.0 / np.maximum(norm2, 1e-300), 0.0)
        return np.where(mask, w_row[:, None], 0.0)
    top = float(np.max(np.abs(y0))) if y0.size else 0.0
    s = np.maximum(np.where(mask, sigma, 0.0), max(1e-6 * top, 1e-300))
    return np.where(mask, 1.0 / (s * s), 0.0)


def fit_rough(
    y: np.ndarray,
    step_deg: float,
    quantity: str,
    n=None,
    sigma_y: np.ndarray | None = None,
    options: RoughOptions | None = None,
    budget: work.WorkBudget | None = None,
) -> RoughFit:
    """Fit the rough regime to ``y`` (G, G) in ``quantity`` (NaN = not measured), refractive
    index ``n``, per-sample noise σ ``sigma_y`` (same shape; None: 0). See the module doc."""
    opts = options or RoughOptions()
    phi, _, _, _ = grid_directions(float(step_deg))
    g = phi.size
    PI, PR = np.meshgrid(phi, phi, indexing="ij")
    mask = np.isfinite(y)
    yz = np.where(mask, y, 0.0)
    sig = np.zeros_like(yz) if sigma_y is None else np.where(mask, sigma_y, 0.0)
    lam = np.where(mask, lambert_shape(quantity, PI, PR, step_deg), 0.0)
    K0 = np.where(mask, quantity_factor(quantity, PI, PR, step_deg, 1.0, n, 1.0), 1.0)
    w = sample_weights(yz, mask, sigma_y)
    mbin = half_vector_index(g)
    mb = mbin[mask]

    # the floor's first guess: a low quantile of data / lambert (facets only add)
    rho0 = 0.0
    if opts.fit_diffuse:
        ratio = yz[mask] / np.maximum(lam[mask], 1e-300)
        rho0 = max(float(np.quantile(ratio, 0.02)), 0.0)
    v = np.where(mask, (yz - rho0 * lam) / K0, 0.0)
    d0 = initial_lengths(v, mask, sig / K0 + 1e-300, opts.occupied_sigma)
    occupied = int(np.count_nonzero(d0))
    hm = np.flatnonzero(np.bincount(mb, minlength=2 * g + 2))
    hm = hm[(hm * step_deg / 2 > 0) & (hm * step_deg / 2 < 180)]
    observed = (float(hm.min() * step_deg / 2), float(hm.max() * step_deg / 2))
    if occupied == 0:
        raise InputError("no half vector holds a facet above the noise")

    def start_lengths(rho_first: float) -> np.ndarray:
        """Every half vector the data hold starts with some length (the fixed point can only
        scale a bin's length, so a bin left at zero could never be revived; one the data do not
        want fades) — but only where the data, less the floor's first guess, stand 3 σ above
        zero summed over the bin's samples, or noise becomes steep facets."""
        vv = np.where(mask, (yz - rho_first * lam) / K0, 0.0)
        dd = initial_lengths(vv, mask, sig / K0 + 1e-300, opts.occupied_sigma)
        if not dd.any():
            dd = d0
        if sigma_y is not None and np.any(sig[mask] > 0):
            zz = (yz - rho_first * lam)[mask] / np.maximum(sig[mask], 1e-300)
            cnt = np.bincount(mb, minlength=2 * g + 2)
            supported = np.bincount(mb, zz, 2 * g + 2) >= 3.0 * np.sqrt(np.maximum(cnt, 1))
        else:
            supported = np.ones(2 * g + 2, bool)
        seed_len = np.zeros_like(dd)
        seed_len[hm] = 1e-6 * dd.max()
        out = np.where(supported, np.maximum(dd, seed_len), 0.0)
        fill = None
        core = np.flatnonzero(supported & (dd > 0))
        if TAILS_INTO_NOISE and core.size:
            # observed bins beyond the supported core, each below the noise alone, start on the
            # tails' law too: the fixed point then keeps what the data want of them, jointly
            # with the floor, instead of the floor taking all their light
            m = np.arange(dd.size)
            held = np.zeros(dd.size, bool)
            held[hm] = True
            fill = held & ~supported & ((m < core.min()) | (m > core.max()))
        tails = extrapolated_tails(dd, hm, step_deg, fill=fill)
        return np.where(tails > 0, tails, out)

    # two starts: the floor's first guess taken out first (a narrow lobe on a diffuse floor),
    # or none (a heavy-tailed lobe whose tails reach every sample, which a floor taken out first
    # would cut off and then imitate); the misfit decides between them
    starts = [("floor first", start_lengths(rho0))]
    if rho0 > 0:
        starts.append(("tails first", start_lengths(0.0)))

    best: RoughFit | None = None
    summaries = []
    stages = (opts.iterations // 2, opts.iterations - opts.iterations // 2)
    combos = [(sl, p, sd) for sl in starts for p in opts.processes for sd in opts.seeds]
    for (start_name, d_start), process, seed in combos:
        L = d_start.copy()
        cand = None
        its = 0
        for stage_its in stages:
            # the pieces are laid out again from the current lengths at each stage, so a
            # bin that grew gets its share of pieces
            st = build_structure(L, step_deg, opts.target_facets, opts.max_facets, process, seed)
            for _ in range(stage_its):
                its += 1
                prof = structure_profile(st, L)
                misfit, c, rho, model, A = _model(
                    prof, step_deg, K0, quantity, mask, lam, yz, w, opts.fit_diffuse, opts.response
                )
                if cand is None or misfit < cand[0]:
                    cand = (misfit, prof, c, rho, model, its, st, L[st.bins] * st.share)
                if budget is not None and budget.exhausted(opts.work_share):
                    break
                # the fixed point: each bin's length times data/model in that bin
                target = (yz - rho * lam)[mask]
                cA = c * A[mask]
                num = np.bincount(mb, w[mask] * target * cA, minlength=2 * g + 2)
                den = np.bincount(mb, w[mask] * cA * cA, minlength=2 * g + 2)
                ok = (den > 0) & (L > 0)
                r = np.ones_like(L)
                r[ok] = np.clip(num[ok] / den[ok], 0.2, 5.0)
                L = L * r**RATE_EXP
                # a bin the data do not want fades, but stays a facet (x must increase)
                L = np.where(L > 0, np.maximum(L, 1e-6 * L.max()), 0.0)
        summaries.append(
            {
                "start": start_name,
                "process": list(process),
                "seed": seed,
                "misfit": cand[0],
                "iterations": cand[5],
            }
        )
        if best is None or cand[0] < best.misfit:
            misfit, prof, c, rho, model, its, st_c, L_c = cand
            best = RoughFit(prof, c, rho, model, misfit, process, seed, its, occupied, observed)
            best.structure, best.lengths = st_c, L_c
        if budget is not None and budget.exhausted(opts.work_share):
            break
    best.candidates = summaries
    if sigma_y is not None:
        _prune_below_noise(best, yz, mask, w, lam, K0, sig, hm, quantity, step_deg, opts)
    if opts.polish_iterations:
        _polish(best, yz, mask, w, lam, K0, quantity, step_deg, opts, budget)
    if opts.swap_proposals:
        _swap_search(best, yz, mask, w, lam, K0, quantity, step_deg, opts, budget)
    return best


def _swap_search(fit, yz, mask, w, lam, K0, quantity, step_deg, opts, budget) -> None:
    """Local search on the order: swap two facets up to ``swap_reach`` apart (which moves the
    heights between them, and so the shadows), kept when the exact forward model's misfit falls.
    The fixed point sets each bin's total; this sets where its facets sit, which is what the
    incidence-to-incidence pattern of a bin's readings (its shadowing) depends on. A seeded
    generator and a fixed number of proposals: the same input gives the same order. Works on
    the measured cells only (a vector), the full grid rebuilt once at the end."""
    st, L = fit.structure, fit.lengths
    rng = np.random.default_rng(12345)
    order = np.arange(L.size)
    # a swap moves no slope, so the slope law (and the quantity factor) stays
    Kf = K0 * out_of_plane_gain(fit.profile, quantity, K0.shape[0], step_deg)
    K0m = Kf[mask]
    lamm, ym, wm = lam[mask], yz[mask], w[mask]

    def profile_of(o):
        s2 = _Structure(st.bins[o], st.sin_a[o], st.cos_a[o], st.share[o])
        return facets_profile(s2, L[o])

    def misfit_of(prof):
        if len(opts.response) > 1:  # the response spreads a cell into its neighbours
            A = apply_response(Kf * visible_measure(prof, step_deg), opts.response)[mask]
        else:
            A = K0m * visible_measure(prof, step_deg)[mask]
        work.charge(work.MISFIT_CELL_UNITS * mask.size)
        c, rho = fit_scale_diffuse(A, lamm, ym, wm, opts.fit_diffuse)
        return float(np.sum(wm * (c * A + rho * lamm - ym) ** 2))

    best_m, best_prof = fit.misfit, fit.profile
    accepted = 0
    for _ in range(opts.swap_proposals):
        if budget is not None and budget.exhausted(opts.work_share):
            break
        i = int(rng.integers(0, L.size))
        j = int(np.clip(i + rng.integers(-opts.swap_reach, opts.swap_reach + 1), 0, L.size - 1))
        if i == j or st.bins[order[i]] == st.bins[order[j]]:
            continue
        o2 = order.copy()
        o2[i], o2[j] = o2[j], o2[i]
        prof = profile_of(o2)
        m = misfit_of(prof)
        if m < best_m:
            best_m, best_prof, order = m, prof, o2
            accepted += 1
    if accepted:
        m, c, rho, model, _ = _model(
            best_prof, step_deg, K0, quantity, mask, lam, yz, w, opts.fit_diffuse, opts.response
        )
        fit.misfit, fit.profile, fit.scale, fit.diffuse, fit.model = m, best_prof, c, rho, model
        fit.structure = _Structure(
            st.bins[order], st.sin_a[order], st.cos_a[order], st.share[order]
        )
        fit.lengths = L[order]
    fit.swaps = accepted


def _prune_below_noise(fit, yz, mask, w, lam, K0, sig, observed, quantity, step_deg, opts):
    """Facets of observed bins whose reading never reaches twice the noise σ of any of their
    bin's samples are not supported by the data: their length goes to ~0 (1e-9 of the largest;
    a facet stays so that x increases), so noise does not enter d(h) nor the rms slope. Kept
    when the misfit does not grow by more than 1 %."""
    st, L = fit.structure, fit.lengths
    g = yz.shape[0]
    prof = facets_profile(st, L)
    Vp = visible_measure(prof, step_deg)
    K = K0 * out_of_plane_gain(prof, quantity, g, step_deg)
    if len(opts.response) > 1:
        A = np.where(mask, fit.scale * apply_response(K * Vp, opts.response), 0.0)
    else:
        A = np.where(mask, fit.scale * K * Vp, 0.0)
    mb = half_vector_index(g)
    snr = np.zeros(2 * g + 2)
    np.maximum.at(snr, mb[mask], A[mask] / np.maximum(sig[mask], 1e-300))
    obs = np.zeros(2 * g + 2, bool)
    obs[observed] = True
    weak = obs & (snr < 2.0)
    if not weak[st.bins].any():
        return
    L2 = np.where(weak[st.bins], 1e-9 * L.max(), L)
    prof2 = facets_profile(st, L2)
    misfit, c, rho, model, _ = _model(
        prof2, step_deg, K0, quantity, mask, lam, yz, w, opts.fit_diffuse, opts.response
    )
    if misfit <= 1.01 * fit.misfit:
        fit.profile, fit.scale, fit.diffuse, fit.model, fit.misfit = prof2, c, rho, model, misfit
        fit.lengths = L2
        fit.pruned = int(np.count_nonzero(weak[st.bins]))


def _facet_visibility(prof: Profile, step_deg: float, fac: np.ndarray, ii, jj) -> np.ndarray:
    """Fraction of facet ``fac[p]`` lit from grid index ``ii[p]`` and seen from ``jj[p]``: the
    forward model's per-facet terms (estimation._kernels.grid_scatter), for chosen pairs."""
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    x, z = prof.x, prof.z
    cT = lit_boundaries(x - x[0], z - z[0], sin_phi, cos_phi, past, False, prof.width)
    work.charge_forward(prof.n_facets, sin_phi.size)
    c1, r1 = cT[fac, ii], past[ii]
    c2, r2 = cT[fac, jj], past[jj]
    lo = np.maximum(np.where(r1, c1, 0.0), np.where(r2, c2, 0.0))
    hi = np.minimum(np.where(r1, 1.0, c1), np.where(r2, 1.0, c2))
    return np.clip(hi - lo, 0.0, None)


def _polish(fit, yz, mask, w, lam, K0, quantity, step_deg, opts, budget) -> None:
    """Per-facet lengths fitted to the samples of their bin (beyond the per-bin fixed point).

    A bin holds a few facets at different places, so at each measured pair its reading is the sum
    of their lit-and-seen lengths — a linear model in the facets' lengths for a fixed geometry:
    y'(i, j) = c·K(i, j)·Σ_k L_k·vis_k(i, j). For each bin a non-negative least-squares solve,
    with a ridge toward the current lengths (a trust region, as the geometry moves with the
    lengths), then the geometry is recomputed; a few rounds. This removes most of the scatter
    that the random placement of a bin's few facets leaves between incidence angles. Work is
    charged as one forward model per round."""
    st = fit.structure
    g = yz.shape[0]
    ii, jj = np.nonzero(mask)
    m = ii + jj + 2
    by_bin: dict[int, np.ndarray] = {}
    order = np.argsort(m, kind="stable")
    bounds = np.flatnonzero(np.diff(m[order])) + 1
    for grp in np.split(order, bounds):
        if grp.size:
            by_bin[int(m[grp[0]])] = grp
    facets_of: dict[int, np.ndarray] = {}
    forder = np.argsort(st.bins, kind="stable")
    fb = np.flatnonzero(np.diff(st.bins[forder])) + 1
    for grp in np.split(forder, fb):
        if grp.size and int(st.bins[grp[0]]) in by_bin:
            facets_of[int(st.bins[grp[0]])] = grp
    if not facets_of:
        return
    pairs_f, pairs_s, spans = [], [], {}
    at = 0
    for b, fs in facets_of.items():
        ss = by_bin[b]
        pairs_f.append(np.repeat(fs, ss.size))
        pairs_s.append(np.tile(ss, fs.size))
        spans[b] = (at, at + fs.size * ss.size)
        at += fs.size * ss.size
    pf, ps = np.concatenate(pairs_f), np.concatenate(pairs_s)
    L = fit.lengths.copy()
    yv, wv, lamv = yz[ii, jj], w[ii, jj], lam[ii, jj]

    def evaluate(L):
        prof = facets_profile(st, L)
        K = K0 * out_of_plane_gain(prof, quantity, g, step_deg)
        vis = _facet_visibility(prof, step_deg, pf, ii[ps], jj[ps])
        scale_L = 1.0 / float(np.sum(L * st.sin_a))  # lengths in the unit-width frame
        Kv = K[ii, jj]
        pred = np.bincount(ps, vis * (L[pf] * scale_L), minlength=ii.size) * Kv
        c, rho = fit_scale_diffuse(pred, lamv, yv, wv, opts.fit_diffuse)
        misfit = float(np.sum(wv * (c * pred + rho * lamv - yv) ** 2))
        return {"L": L, "prof": prof, "vis": vis, "scale_L": scale_L, "Kv": Kv, "pred": pred,
                "c": c, "rho": rho, "misfit": misfit}  # fmt: skip

    cur = evaluate(L)
    for _ in range(opts.polish_iterations):
        if budget is not None and budget.exhausted(opts.work_share):
            break
        target = yv - cur["rho"] * lamv
        newL = cur["L"].copy()
        for b, fs in facets_of.items():
            ss = by_bin[b]
            a0, a1 = spans[b]
            A = cur["vis"][a0:a1].reshape(fs.size, ss.size).T  # (samples, facets)
            sw = np.sqrt(wv[ss])
            A = A * (cur["c"] * cur["Kv"][ss] * cur["scale_L"] * sw)[:, None]
            rhs = target[ss] * sw
            lam_r = POLISH_RIDGE * np.sqrt(max(float(np.sum(A * A)) / fs.size, 1e-300))
            Aa = np.vstack([A, lam_r * np.eye(fs.size)])
            ba = np.concatenate([rhs, lam_r * cur["L"][fs]])
            sol, _ = linalg.nnls(Aa, ba, maxiter=50 * fs.size)
            newL[fs] = sol
        newL = np.maximum(newL, 1e-6 * newL.max())
        # the geometry moves with the lengths: a step is taken only where it lowers the misfit
        # (backtracking), else the polish stops
        for t in (0.7, 0.35, 0.15):
            trial = evaluate(cur["L"] ** (1 - t) * newL**t)
            if trial["misfit"] < cur["misfit"]:
                cur = trial
                break
        else:
            break
    prof, L = cur["prof"], cur["L"]
    if prof is not fit.profile:
        # the full forward model of the chosen profile, not the per-pair sums
        misfit, c, rho, model, _ = _model(
            prof, step_deg, K0, quantity, mask, lam, yz, w, opts.fit_diffuse, opts.response
        )
        if misfit < fit.misfit:
            fit.profile, fit.scale, fit.diffuse, fit.model, fit.misfit = prof, c, rho, model, misfit
            fit.lengths, fit.polished = L, True
