"""One estimate from a measured in-plane slice, whatever its quantity and sampling.

This is what ``microbrdf estimate`` runs on a CSV (docs/estimator.md §7, docs/rough-regime.md):

1. the input quantity (V, the flatland BRDF, or the in-plane slice of an isotropic 3-D BRDF;
   estimation.quantities) and its noise, from second differences along each incidence's sweep
   (or the user's);
2. a Lambertian floor: first guessed from the data's low quantile (facets only add light), then
   fitted with the facets' part; it is kept out of d(h) and reported as an albedo;
3. the regime, from the data: few isolated half-vector bins above the noise → the paper's join
   (estimation.estimator); a continuum → the rough regime (estimation.rough);
4. the output: unit width whenever the input is a BRDF (fillers included); one global scale
   between the data and the profile's quantity, fitted and reported; the residual in the input's
   units, the per-incidence relative L2 on the lobe, and one-line flags for what the data do not
   support (a residual above the noise, hidden fillers whose depth the data do not fix, a scale
   far from a calibrated BRDF's, half vectors the data never saw).

Angles in degrees; arrays (G, G) indexed [phi_i, phi_r], NaN = not measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from estimation import budget as work
from estimation import linalg
from estimation.errors import InputError
from estimation.estimator import EstimateOptions, estimate_profile, rough_pieces
from estimation.forward import grid_directions, visible_measure
from estimation.grid import checked_grid
from estimation.profile import Profile
from estimation.quantities import (
    QUANTITIES,
    UNITS,
    describe_index,
    lambert_shape,
    quantity_factor,
    rms_slope,
)
from estimation.response import Response, apply_response, response_weights
from estimation.rough import (
    RoughOptions,
    fit_rough,
    fit_scale_diffuse,
    initial_lengths,
    sample_weights,
)
from estimation.slope_law import profile_slope_law

#: Regimes of the estimator.
REGIMES = ("auto", "paper", "rough")


@dataclass(frozen=True)
class MeasuredOptions:
    quantity: str = "visible"
    ior: complex | float | None = None
    noise: tuple[float, float] | None = None  # (relative, absolute in the input's units)
    regime: str = "auto"
    max_facets: int = 2000
    max_search_faces: int = 16
    time_budget_s: float = 20.0
    #: seconds after which the wall-clock guard stops the work (None: the time budget)
    guard_s: float | None = None
    refine: bool | None = None
    fit_diffuse: bool = True
    #: the instrument's angular response the data were measured through (None: none known;
    #: estimation.response): the model is seen through it before it meets the data
    response: Response | None = None


@dataclass
class MeasuredEstimate:
    profile: Profile
    regime: str
    quantity: str
    model: np.ndarray  # the estimate's quantity (facets + floor) on the grid
    scale: float
    diffuse_albedo: float
    noise: tuple[float, float]
    flags: list[str]
    report_extra: dict
    paper: object | None = None  # estimation.estimator.Estimate in the paper regime
    notes: list[str] = field(default_factory=list)

    def report(self) -> dict:
        return self.report_extra


def sample_noise(y: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(relative, absolute) σ of one sample.

    From Helmholtz reciprocity where >= 20 pairs were measured in both orders and they include
    the signal's top (estimation.faces; 0 for exact data). Otherwise from second differences
    along φr within each incidence row, e = (y[k−1] − 2y[k] + y[k+1])/√6, which has the noise's
    σ where the signal is locally linear: the absolute part from samples below 2 % of the
    maximum, the relative part from those above 20 %, each a robust (MAD) estimate. Exact
    piecewise-constant data give 0; a smooth exact lobe gives an upper bound (its curvature)."""
    from estimation.faces import _reciprocity_noise

    both = mask & mask.T
    if both.sum() >= 40 and np.max(np.where(both, y, -np.inf)) >= 0.5 * np.nanmax(y):
        # both orders of >= 20 pairs, the signal's top among them: reciprocity gives the noise
        rec = _reciprocity_noise(np.where(mask, y, np.nan))
        if rec is not None:
            return rec[1], rec[0]
    ok = mask[:, :-2] & mask[:, 1:-1] & mask[:, 2:]
    if ok.sum() < 20:
        return 0.0, 0.0
    y0 = np.where(mask, y, 0.0)
    e = (y0[:, :-2] - 2 * y0[:, 1:-1] + y0[:, 2:])[ok] / np.sqrt(6.0)
    c = y0[:, 1:-1][ok]
    top = float(np.max(np.abs(y0)))
    if top <= 0:
        return 0.0, 0.0
    low = np.abs(c) < 0.02 * top
    ab = 1.4826 * float(np.median(np.abs(e[low]))) if low.sum() >= 20 else 0.0
    high = c > 0.2 * top
    rel = 0.0
    if high.sum() >= 20:
        q = 1.4826 * float(np.median(np.abs(e[high]) / c[high]))
        rel = float(np.sqrt(max(q * q - (ab / float(np.median(c[high]))) ** 2, 0.0)))
    if ab <= 1e-12 * top:
        ab = 0.0
    if rel <= 1e-10:
        rel = 0.0
    return rel, ab


#: a paper-regime estimate claims to reproduce every sample: more samples than this many σ off
#: (Gaussian noise: 6e-7 of them) than :func:`local_misfit` allows mean a local misfit, which an
#: rms over the whole grid — most of it zeros or floor the estimate matches — dilutes
OUTLIER_SIGMA = 5.0


def local_misfit(z: np.ndarray) -> str | None:
    """``z``: |model − data| / σ of each measured sample. None when at most max(3, 0.1 %) of the
    samples are more than :data:`OUTLIER_SIGMA` off; else what to say ("N of M samples off by
    more than 5 σ, up to K σ"). On a ray-cast 3-D surface of three facets (docs/rough-regime.md) the
    rms was 2.1 σ over 32,041 samples while 149 of them were off by up to 88 σ (24 % of max V)."""
    n_out = int(np.count_nonzero(z > OUTLIER_SIGMA))
    if n_out <= max(3, int(0.001 * z.size)):
        return None
    return (
        f"{n_out} of {z.size} samples off by more than {OUTLIER_SIGMA:g} σ "
        f"(up to {float(np.max(z)):.3g} σ)"
    )


def lobe_misfit(model: np.ndarray, y: np.ndarray, mask: np.ndarray, phi: np.ndarray) -> dict:
    """Relative L2 per incidence angle (row φi) on the lobe (samples ≥ 1 % of their row's
    maximum), with one global scale fitted over all lobe samples: the acceptance metric of
    `forward(estimate(x))` against x."""
    y0 = np.where(mask, y, 0.0)
    rows = np.flatnonzero(mask.any(axis=1))
    lobe = np.zeros_like(mask)
    for i in rows:
        top = float(np.max(y0[i]))
        if top > 0:
            lobe[i] = mask[i] & (y0[i] >= 0.01 * top)
    m, d = model[lobe], y0[lobe]
    mm = linalg.dot(m, m)
    s = linalg.dot(m, d) / mm if m.size and mm > 0 else 1.0
    per = {}
    for i in rows:
        sel = lobe[i]
        if sel.sum() == 0:
            continue
        num = linalg.norm(s * model[i][sel] - y0[i][sel])
        per[f"{phi[i]:.10g}"] = num / max(linalg.norm(y0[i][sel]), 1e-300)
    worst = max(per.values()) if per else 0.0
    return {"scale": s, "per_incidence": per, "worst": worst, "incidences": len(per)}


def directional_albedo(prof: Profile, step_deg: float, n, scale: float, rho: float) -> np.ndarray:
    """The estimate's directional albedo at every incidence φi of the grid: the share of the
    incident flux that its facets send into the grid's directions, scale × Σ_j F(θd)·V(i, j)·
    cos θd / (W sin φi) — the flatland ∫ f2 cos θo dθo, which the isotropic 3-D extension
    keeps — plus the floor's albedo ρ. Geometry alone keeps the facets' share ≤ 1 (a mirror
    sends what its lit length intercepts; what it cannot see leaves the model); a fitted scale
    above 1 can break it."""
    from estimation.fresnel import fresnel_reflectance

    phi, _, _, _ = grid_directions(float(step_deg))
    PI, PR = np.meshgrid(np.radians(phi), np.radians(phi), indexing="ij")
    td = 0.5 * (PI - PR)
    V = visible_measure(prof, step_deg)
    flux = np.sum(fresnel_reflectance(td, n) * V * np.cos(td), axis=1)
    return scale * flux / (prof.width * np.sin(np.radians(phi))) + rho


#: off the lobe, a sample enters the log misfit only above this many σ of its noise (the log of
#: a reading near the noise is the noise's: at 10 σ it scatters by 0.1)
LOG_MIN_SIGMA = 10.0


def region_misfit(model, y, mask, sigma, floor_part, phi) -> dict:
    """How well, region by region, on the measured samples of each incidence row: the **lobe**
    (≥ 1 % of the row's maximum: relative L2, mean and worst over the incidences), the
    **wings** (below it, where the facets give most of the model) and the **floor** (below it,
    where the Lambertian part ``floor_part`` is at least half the model): each the rms of
    ln(model / data) over its samples above :data:`LOG_MIN_SIGMA` σ, with their counts; off the
    lobe, the rms residual in σ over every measured sample; and the incidences whose off-lobe
    samples the model misses beyond the noise (rms above 3 σ)."""
    y0 = np.where(mask, y, 0.0)
    top = np.max(y0, axis=1, keepdims=True)
    lobe = mask & (y0 >= 0.01 * top) & (top > 0)
    usable = mask & ~lobe & (y0 > LOG_MIN_SIGMA * sigma) & (model > 0)
    floor = usable & (floor_part >= 0.5 * model)
    wings = usable & ~floor
    logr = np.log(np.where(usable, model, 1.0) / np.where(usable, y0, 1.0))
    off = mask & ~lobe
    noisy = bool(np.any(sigma[mask] > 0))  # exact data have no σ to count residuals in
    z2 = ((model - y0) / np.where(sigma > 0, sigma, 1.0)) ** 2 if noisy else np.zeros_like(y0)

    def log_rms(sel):
        return float(np.sqrt(np.mean(logr[sel] ** 2))) if sel.any() else None

    per = lobe_misfit(model, y, mask, phi)["per_incidence"]
    off_rows, missed = {}, []
    for i in np.flatnonzero(off.any(axis=1)):
        row = (np.arange(y.shape[0]) == i)[:, None]
        off_rows[f"{phi[i]:.10g}"] = log_rms(usable & row)
        if noisy and (off & row).sum() >= 10 and np.sqrt(np.mean(z2[off & row])) > 3.0:
            missed.append(f"{phi[i]:.10g}")
    return {
        "lobe": {
            "samples": int(lobe.sum()),
            "relative_l2_mean": float(np.mean(list(per.values()))) if per else None,
            "relative_l2_worst": float(max(per.values())) if per else None,
        },
        "wings": {"samples": int(wings.sum()), "log_rms": log_rms(wings)},
        "floor": {"samples": int(floor.sum()), "log_rms": log_rms(floor)},
        "off_lobe": {
            "samples": int(off.sum()),
            "above_log_threshold": int(usable.sum()),
            "log_rms": log_rms(usable),
            "log_rms_per_incidence": off_rows,
            "residual_rms_sigma": (
                float(np.sqrt(np.mean(z2[off]))) if off.any() and noisy else None
            ),
        },
        "incidences_not_followed": missed,
    }


#: Fewer measured samples than this and no floor is guessed (the 2 % quantile of a handful of
#: samples is the facets' light itself).
MIN_FLOOR_SAMPLES = 50


def _floor_guess(y, mask, lam, sigma, fit: bool) -> float:
    """A Lambertian albedo under the data: the 2 % quantile of data/lambert, kept only when it
    stands above the noise (exact facet data, whose floor is 0, give exactly 0)."""
    if not fit or np.count_nonzero(mask) < MIN_FLOOR_SAMPLES:
        return 0.0  # too few samples to tell a floor from the facets' own light
    ratio = y[mask] / np.maximum(lam[mask], 1e-300)
    rho = float(np.quantile(ratio, 0.02))
    if rho <= 0:
        return 0.0
    if np.median(rho * lam[mask]) <= 3.0 * np.median(sigma[mask]):
        return 0.0
    return rho


def choose_regime(v, mask, sigma_v, opts: MeasuredOptions):
    """'paper' when at most ``max_search_faces`` half-vector bins hold a facet above the noise
    (few isolated peaks: the join search can run), else 'rough'. Returns (regime, bins, d(h))."""
    exact = not np.any(sigma_v[mask] > 0)
    # the paper's face threshold for exact data (estimator.extract_faces); noise: 4 σ
    d = initial_lengths(np.where(mask, v, 0.0), mask, sigma_v, 4.0, 1e-9 if exact else 1e-4)
    n = int(np.count_nonzero(d))
    if opts.regime != "auto":
        return opts.regime, n, d
    return ("paper" if n <= opts.max_search_faces else "rough"), n, d


def estimate_measured(y: np.ndarray, step_deg: float, opts: MeasuredOptions) -> MeasuredEstimate:
    """Estimate a cross-section from the in-plane slice ``y`` (G, G) of ``opts.quantity``."""
    if opts.quantity not in QUANTITIES:
        raise InputError(f"unknown quantity {opts.quantity!r}")
    if opts.regime not in REGIMES:
        raise InputError(f"unknown regime {opts.regime!r} (one of {', '.join(REGIMES)})")
    if not (1 <= opts.max_facets <= 100_000):
        raise InputError(f"--max-facets must be between 1 and 100000, got {opts.max_facets}")
    _, y, mask, top = checked_grid(y, step_deg)
    budget = work.WorkBudget(opts.time_budget_s, opts.guard_s)
    with work.active(budget):
        return _estimate(y, mask, top, step_deg, opts, budget)


def _estimate(y, mask, top, step_deg, opts, budget) -> MeasuredEstimate:
    phi, _, _, _ = grid_directions(float(step_deg))
    PI, PR = np.meshgrid(phi, phi, indexing="ij")
    q, n = opts.quantity, opts.ior
    auto_noise = opts.noise is None
    rel, ab = sample_noise(y, mask) if auto_noise else opts.noise
    sigma = np.sqrt(ab**2 + (rel * np.where(mask, y, 0.0)) ** 2)
    if rel or ab:
        sigma = np.maximum(sigma, 1e-6 * top)  # no sample is known better than that
    lam = lambert_shape(q, PI, PR, step_deg)
    K0 = quantity_factor(q, PI, PR, step_deg, 1.0, n, 1.0)
    rho0 = _floor_guess(y, mask, lam, sigma, opts.fit_diffuse)
    v = np.where(mask, (y - rho0 * lam) / K0, np.nan)
    if not np.nanmax(v) > 0:
        raise InputError(
            f"the diffuse floor (albedo {rho0:.3g}) explains every measured value: nothing is "
            "left for facets (--diffuse none keeps it all for them)"
        )
    regime, occupied, d0 = choose_regime(v, mask, sigma / K0, opts)
    flags: list[str] = []
    notes: list[str] = []
    extra: dict = {}
    paper = None
    w = sample_weights(np.where(mask, y, 0.0), mask, sigma)
    yz = np.where(mask, y, 0.0)
    resp = opts.response if opts.response is not None and not opts.response.identity else None
    kernel = tuple(response_weights(resp, step_deg)) if resp is not None else (1.0,)

    def model_of(prof: Profile, fit_scale: bool):
        Vp = visible_measure(prof, step_deg)
        law = profile_slope_law(prof) if q == "brdf3d" else None
        if law is not None and not law.s[0] > 0:
            return None
        K = quantity_factor(q, PI, PR, step_deg, prof.width, n, law=law)
        KV = K * Vp if resp is None else apply_response(K * Vp, kernel)
        A = np.where(mask, KV, 0.0)
        if fit_scale:
            c, rho = fit_scale_diffuse(A[mask], lam[mask], yz[mask], w[mask], opts.fit_diffuse)
        else:
            c, rho = 1.0, rho0
        return c, rho, (c * K * Vp if resp is None else c * KV) + rho * lam

    floor_check = None
    if regime == "paper":
        paper = _paper(v, step_deg, opts, auto_noise, rel, ab, K0, mask, budget)
        if paper.profile.n_facets > opts.max_facets:
            notes.append(
                f"the paper's join gave {paper.profile.n_facets} facets, more than --max-facets "
                f"{opts.max_facets}: the rough regime instead"
            )
            regime, paper = "rough", None
    if regime == "paper":
        raw = paper.profile
        bottoms = _filler_vertices(paper, step_deg) if raw.n_facets > len(paper.faces) else []
        if bottoms:
            raw, bottoms, raised = _shallowest_fillers(raw, bottoms, v, mask, step_deg, sigma / K0)
            if raised:
                notes.append(
                    f"{raised} hidden groove bottom(s) raised to the shallowest depth that keeps "
                    "the residual (V does not fix their depth)"
                )
        prof = raw.normalised()
        if q != "visible":
            prof = prof.scaled(1.0 / prof.width)
        # V input: the profile is in V's unit, no scale to fit; a BRDF: the unit-width profile's
        # quantity against the data, one global scale (1 for a calibrated BRDF)
        fitted = model_of(prof, fit_scale=q != "visible")
        if fitted is None:
            raise InputError("the estimate is flat: a 3-D BRDF needs a profile with slopes")
        scale, rho, model = fitted
        notes += list(paper.notes)
        extra.update(paper.report())
        extra["profile"] = {"x": prof.x.tolist(), "z": prof.z.tolist()}
        if bottoms:
            flags.append(
                f"{len(bottoms)} hidden groove bottom(s) where no light reaches: the data do not "
                "fix their depth (shown at the shallowest that fits; uncertainty unbounded)"
            )
            extra["vertex_uncertainty_unbounded"] = bottoms
            std = extra.get("vertex_std")
            if std is not None and len(std) == prof.n_facets + 1:
                for j in bottoms:
                    std[j] = None
    else:
        # a dense grid (a simulated or fully scanned sample): the paper's faces split into
        # pieces and ordered on V (estimation.estimator's many-face path) may fit better; it
        # is tried after the statistical profile, with half the work kept for it
        dense = mask.mean() > 0.3
        faces_n = occupied
        alternative = (
            dense and faces_n <= 400 and int(np.sum(rough_pieces(d0[d0 > 0]))) <= opts.max_facets
        )
        # a share of the work is kept for the floor's check (FLOOR_CHECK_SHARE) and, on a dense
        # grid, half for the alternative
        share = (0.5 if alternative else 1.0) - (FLOOR_CHECK_SHARE if opts.fit_diffuse else 0.0)
        ropts = RoughOptions(
            max_facets=opts.max_facets,
            fit_diffuse=opts.fit_diffuse,
            work_share=share,
            response=kernel,
        )
        fit = fit_rough(y, step_deg, q, n, sigma, ropts, budget)
        floor_check = None
        if fit.diffuse > 0 and not (rel == 0 and ab == 0):
            floor_check = _tails_alone(y, step_deg, q, n, sigma, fit, opts, share, budget)
        prof, scale, rho, model = fit.profile, fit.scale, fit.diffuse, fit.model
        misfit = fit.misfit
        chosen = "statistical"
        if alternative and not budget.exhausted():
            try:
                alt = estimate_profile(
                    v,
                    step_deg,
                    EstimateOptions(
                        refine=opts.refine,
                        time_budget_s=budget.left() / (work.UNITS_PER_SECOND * work.WORK_SHARE),
                        guard_s=max(0.0, budget.guard_at - time.perf_counter()),
                    ),
                )
                budget.charge(alt.work["work_units"])
                budget.guard_fired |= bool(alt.work["wall_clock_guard_fired"])
                aprof = alt.profile.normalised()
                if alt.profile.n_facets <= opts.max_facets:
                    if q != "visible":
                        aprof = aprof.scaled(1.0 / aprof.width)
                    fitted = model_of(aprof, fit_scale=True)
                    if fitted is not None:
                        ac, arho, amodel = fitted
                        amisfit = float(np.sum(w * (amodel - yz) ** 2))
                        if amisfit < misfit:
                            prof, scale, rho, model, misfit = aprof, ac, arho, amodel, amisfit
                            chosen = "faces ordered on V"
                            notes += list(alt.notes)
            except InputError:
                pass
        if q == "visible":
            prof = prof.scaled(scale)  # V's unit: the unit-width profile times the scale
            scale = 1.0
        lo, hi = fit.observed_h_deg
        extra.update(
            {
                "facets_found": prof.n_facets,
                "rough": {
                    "construction": chosen,
                    "occupied_bins": fit.occupied_bins,
                    "process": list(fit.process),
                    "seed": fit.seed,
                    "iterations": fit.iterations,
                    "candidates": fit.candidates,
                    "rms_slope": rms_slope(prof),
                    "observed_half_vectors_deg": [lo, hi],
                },
                "vertex_std": None,
                "vertex_uncertainty": (
                    "not per vertex: in the rough regime the profile is one realisation of the "
                    "estimated slope distribution and order statistics"
                ),
            }
        )
        notes.append(
            f"rough regime: {fit.occupied_bins} occupied half-vector bins; normals outside "
            f"{lo:.4g}°–{hi:.4g}° (half vectors the data do not hold) are not estimated"
        )
    r = (model - yz)[mask]
    lobe = lobe_misfit(model, y, mask, phi)
    s_mask = sigma[mask]
    exact = rel == 0 and ab == 0
    outliers = None
    if exact:
        within = float(np.max(np.abs(r))) <= 1e-6 * top
        chi = None
    else:
        zr = np.abs(r) / np.maximum(s_mask, 1e-300)
        chi = float(np.sqrt(np.mean(zr**2)))
        within = chi <= 3.0
        outliers = local_misfit(zr) if regime == "paper" else None
        within = within and outliers is None
    if not within:
        flags.append(
            "the estimate does not reproduce the input within its noise: "
            + (f"rms residual {chi:.3g} σ, " if chi is not None else "exact input, ")
            + (f"{outliers}, " if outliers else "")
            + f"worst incidence {lobe['worst']:.1%} relative L2 on the lobe"
        )
    regions = region_misfit(model, yz, mask, sigma, rho * lam, phi)
    off = regions["off_lobe"]
    if not exact and off["samples"] >= 20 and (off["residual_rms_sigma"] or 0.0) > 3.0:
        flags.append(
            f"off the lobe the estimate misses the data: rms residual "
            f"{off['residual_rms_sigma']:.3g} σ over {off['samples']} samples, rms of "
            f"ln(model/data) {_fmt(off['log_rms'])} (wings {_fmt(regions['wings']['log_rms'])}, "
            f"floor {_fmt(regions['floor']['log_rms'])}); incidences not followed: "
            + (", ".join(f"{k}°" for k in regions["incidences_not_followed"]) or "none alone")
        )
    albedo = directional_albedo(prof, step_deg, n, scale if q != "visible" else 1.0, rho)
    rows = np.flatnonzero(mask.any(axis=1))
    a_rows = albedo[rows]
    energy = {
        "directional_albedo": {f"{phi[i]:.10g}": float(albedo[i]) for i in rows},
        "max": float(np.max(a_rows)) if rows.size else None,
        "conserved": bool(rows.size == 0 or np.max(a_rows) <= 1.0 + 1e-9),
    }
    if not energy["conserved"]:
        k = int(rows[int(np.argmax(a_rows))])
        flags.append(
            f"the estimate reflects more than it receives: directional albedo "
            f"{energy['max']:.3g} at φi = {phi[k]:g}° (scale {scale:.3g} × the facets' share + "
            f"floor {rho:.3g}): the input is not calibrated, or the surface is not single "
            "scattering mirror facets"
        )
    if floor_check is not None:
        floor_check["told_apart"] = bool(
            chi is not None and floor_check["residual_rms_sigma"] ** 2 > FLOOR_CHI2_RATIO * chi**2
        )
    if regime == "rough" and floor_check is not None and not floor_check["told_apart"]:
        extra["diffuse_albedo_bounds"] = [0.0, rho]
        flags.append(
            f"the floor is not determined: the facets' tails alone fit the slice almost as well "
            f"(rms residual {floor_check['residual_rms_sigma']:.3g} σ against "
            f"{chi:.3g} σ with the floor; scale {floor_check['scale']:.3g} against {scale:.3g}): "
            f"the diffuse albedo lies between 0 and {rho:.3g}"
        )
    if floor_check is not None:
        extra["floor_check"] = floor_check
    if resp is not None:
        extra["instrument_response"] = {**resp.as_dict(), "grid_cells": len(kernel)}
        if regime == "paper":
            notes.append(
                "the paper regime's join is made on the data as measured; the instrument's "
                "response enters only the model the report compares with them"
            )
    if q != "visible" and not (0.5 <= scale <= 2.0):
        flags.append(
            f"absolute scale {scale:.3g} fitted between the data and the unit-width profile's "
            f"{q}: the input is not calibrated in {UNITS[q]} (or the surface is not the model's)"
        )
    elif q != "visible" and abs(scale - 1.0) > SCALE_EXPLAIN:
        why = scale_reasons(y, mask, phi, floor_check, resp is not None, q)
        extra["scale_explanation"] = why
        flags.append(
            f"scale {scale:.3g} where a calibrated input with the right index gives 1: "
            + "; ".join(why)
        )
    if budget.guard_fired:
        flags.append(
            f"the wall-clock guard ({budget.guard_seconds:g} s) stopped the estimate "
            "before its work budget: this output may differ from run to run (a slow or loaded "
            "machine: --wall-guard raises it)"
        )
    extra.update(
        {
            "regime": regime,
            "regime_reason": (
                f"{occupied} half-vector bins above the noise "
                + (
                    f"(≤ {opts.max_search_faces}: isolated facets, the paper's join)"
                    if regime == "paper" and opts.regime == "auto"
                    else f"(> {opts.max_search_faces}: a continuum, the rough regime)"
                    if opts.regime == "auto"
                    else "(regime forced by --regime)"
                )
            ),
            "quantity": q,
            "units": UNITS[q],
            "fresnel": describe_index(n),
            "scale": scale,
            "diffuse_albedo": rho,
            "width": prof.width,
            "residual_max": float(np.max(np.abs(r))),
            "residual_rms": float(np.sqrt(np.mean(r**2))),
            "residual_units": UNITS[q],
            "residual_rms_sigma": chi,
            "reproduces_within_noise": bool(within),
            "lobe_relative_l2": lobe,
            "regions": regions,
            "energy": energy,
            "noise_estimate": {"rel": rel, "abs": ab, "source": "data" if auto_noise else "user"},
            "flags": flags,
            "budget": budget.report(),
            "timings": work.timings_report(
                {**extra.get("timings", {}).get("stages_s", {}), "estimate": budget.wall_s()},
                budget.wall_s(),
            ),
        }
    )
    extra["notes"] = list(extra.get("notes", [])) + [
        x for x in notes if x not in extra.get("notes", [])
    ]
    return MeasuredEstimate(
        prof, regime, q, model, scale, rho, (rel, ab), flags, extra, paper, notes
    )


#: the share of the work budget kept for the floor's check (:func:`_tails_alone`)
FLOOR_CHECK_SHARE = 0.1
#: the floor is taken as told apart from the tails when, without it, the χ² is more than this
#: many times the χ² with it. The model is not exact (the cross-section's isotropic extension of
#: a slope mixture), so neither fit need be at the noise: measured, tails alone left 1.46× (two
#: GGX scales, no floor: undetermined) and 1.23× (a core and a long glow), against 1.97× (a Beckmann
#: metal with a floor of 0.043) and 4.3× (a GGX with a floor of 0.05): a margin, not a law
FLOOR_CHI2_RATIO = 1.5


def _tails_alone(y, step_deg, q, n, sigma, fit, opts, share, budget) -> dict:
    """Can the facets' tails stand in for the fitted floor? The rough regime again with no
    floor (the first fit's process and seed, no swap search, :data:`FLOOR_CHECK_SHARE` of the
    work): its rms residual in σ over every measured sample and its scale. When its χ² is
    within :data:`FLOOR_CHI2_RATIO` of the floor's, a long glow (GGX α 0.4 beside a core) and a
    Lambertian floor are the same to the data, and the albedo is only bounded
    (docs/rough-regime.md)."""
    ropts = RoughOptions(
        max_facets=opts.max_facets,
        fit_diffuse=False,
        processes=(fit.process,),
        seeds=(fit.seed,),
        swap_proposals=0,
        work_share=share + FLOOR_CHECK_SHARE,
        response=ropts_response(opts, step_deg),
    )
    alt = fit_rough(y, step_deg, q, n, sigma, ropts, budget)
    mask = np.isfinite(y)
    z = (alt.model - np.where(mask, y, 0.0))[mask] / np.maximum(sigma[mask], 1e-300)
    return {"residual_rms_sigma": float(np.sqrt(np.mean(z * z))), "scale": alt.scale}


#: a fitted scale further than this from 1 (a BRDF input) is explained in the report and flagged
SCALE_EXPLAIN = 0.1
#: a row's top sample this many times both its measured neighbours is a peak the grid does not
#: resolve
UNRESOLVED_RATIO = 3.0


def unresolved_peaks(y: np.ndarray, mask: np.ndarray, phi: np.ndarray) -> dict[str, float]:
    """Incidence rows (φi, deg → ratio) whose largest sample is more than
    :data:`UNRESOLVED_RATIO` times both its measured neighbours along φr: a peak narrower than
    the grid step, which no facet model on this grid can follow in height and width."""
    out: dict[str, float] = {}
    y0 = np.where(mask, y, np.nan)
    for i in np.flatnonzero(mask.any(axis=1)):
        j = int(np.nanargmax(y0[i]))
        top = float(y0[i, j])
        if not top > 0 or j == 0 or j == y0.shape[1] - 1:
            continue
        nb = [float(y0[i, k]) for k in (j - 1, j + 1) if np.isfinite(y0[i, k])]
        if len(nb) == 2 and max(nb) > 0 and top > UNRESOLVED_RATIO * max(nb):
            out[f"{phi[i]:.10g}"] = top / max(nb)
    return out


def scale_reasons(y, mask, phi, floor_check, response_given: bool, q: str) -> list[str]:
    """Why a fitted scale is not 1, each reason one clause (most specific first)."""
    why = []
    peaks = unresolved_peaks(y, mask, phi)
    if peaks:
        k, r = max(peaks.items(), key=lambda kv: kv[1])
        why.append(
            f"{len(peaks)} incidence(s) have a peak narrower than the grid step (at φi = {k}° "
            f"the top sample is {r:.3g}× its neighbours): unresolved"
            + ("" if response_given else "; --aperture-deg/--divergence-deg give the response")
        )
    if floor_check is not None and not floor_check.get("told_apart", True):
        why.append(
            "the floor and the facets' tails trade light here "
            f"(scale {floor_check['scale']:.3g} with the tails alone)"
        )
    why.append(f"or the input is not calibrated in {UNITS[q]}")
    return why


def ropts_response(opts: MeasuredOptions, step_deg: float) -> tuple[float, ...]:
    """The rough regime's response weights for these options ((1.0,): none)."""
    r = opts.response
    return (1.0,) if r is None or r.identity else tuple(response_weights(r, step_deg))


def _fmt(x) -> str:
    return "—" if x is None else f"{x:.3g}"


def _paper(v, step_deg, opts, auto_noise, rel, ab, K0, mask, budget):
    """The paper's estimator on V, with what is left of this estimate's work budget and under
    what is left of its wall-clock guard; its work is charged to this budget, and a guard that
    fires there is this estimate's (the report says so)."""
    eopts = EstimateOptions(
        noise_rel=None if auto_noise else rel,
        noise_abs=None if auto_noise else ab / float(np.median(K0[mask])),
        refine=opts.refine,
        time_budget_s=max(budget.left(), 0.0) / (work.UNITS_PER_SECOND * work.WORK_SHARE),
        guard_s=max(1e-3, budget.guard_at - time.perf_counter()),
    )
    est = estimate_profile(v, step_deg, eopts)
    budget.charge(est.work["work_units"])
    if est.work.get("wall_clock_guard_fired"):
        budget.guard_fired = True
    return est


def _shallowest_fillers(prof: Profile, bottoms, V, mask, step_deg, sigma_v):
    """Raise each hidden groove bottom (a vertex only fillers touch) toward the line between its
    neighbours, to the shallowest depth at which the residual against ``V`` stays as it is (exact
    data: max |residual| <= max(now, 1e-6 of max V); noisy: rms within 0.1 σ of now). A bottom
    raised all the way is removed. Returns (profile, the bottoms left, how many were raised)."""
    top = float(np.nanmax(V))
    exact = not np.any(sigma_v[mask] > 0)
    s_bar = float(np.sqrt(np.mean(sigma_v[mask] ** 2))) if not exact else 0.0

    def resid(p: Profile):
        r = (visible_measure(p, step_deg) - V)[mask]
        return float(np.max(np.abs(r))), float(np.sqrt(np.mean(r**2)))

    rmax0, rrms0 = resid(prof)

    def acceptable(p):
        a, b = resid(p)
        return a <= max(rmax0, 1e-6 * top) if exact else b <= rrms0 + 0.1 * s_bar

    x, z = prof.x.copy(), prof.z.copy()
    raised, removed = 0, []
    for j in bottoms:
        ax, az, bx, bz = x[j - 1], z[j - 1], x[j + 1], z[j + 1]
        rim = min(az, bz)
        depth_now = rim - z[j]
        done = False
        # on the line between the neighbours (no groove), then ever deeper bottoms at a few
        # places across the span: the shallowest that keeps the residual wins
        for frac in (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7):
            for u in (0.5, 0.3, 0.7, 0.15, 0.85):
                tx = ax + u * (bx - ax)
                line = az + u * (bz - az)
                tz = line if frac == 0.0 else rim - frac * depth_now
                if tz <= z[j] or not (ax < tx < bx):
                    continue
                xt, zt = x.copy(), z.copy()
                xt[j], zt[j] = tx, tz
                if acceptable(Profile(xt, zt)):
                    x, z, done = xt, zt, True
                    raised += 1
                    if frac == 0.0:
                        removed.append(j)
                    break
            if done:
                break
    if removed:
        keep = np.setdiff1d(np.arange(x.size), removed)
        x, z = x[keep], z[keep]
    left = [j - sum(r < j for r in removed) for j in bottoms if j not in removed]
    return Profile(x, z), left, raised


def _filler_vertices(est, step_deg: float) -> list[int]:
    """Indices of the vertices that only filler facets touch (a hidden groove's bottom)."""
    from estimation.grid import half_vector_bin

    prof = est.profile
    face_bins = {f.m for f in est.faces}
    bins = half_vector_bin(prof.alpha_deg, step_deg)
    is_face = np.array([b in face_bins for b in bins])
    out = []
    for j in range(1, prof.n_facets):
        if not is_face[j - 1] and not is_face[j]:
            out.append(j)
    return out
