"""Step 4 of the method (paper §3.6): cross-sections of several planes theta → a 3-D structure.

Public names (docs/assembly.md):

* ``estimate_planes(table: BrdfTable, options: PlaneOptions | None = None) -> PlaneEstimates`` —
  one cross-section per plane theta (estimation.estimator.estimate_profile on each plane's V
  grid) and the verdict of :func:`compare_planes`: does the BRDF change with theta? When it does
  not (within the noise), one cross-section stands for all (§3.5): it is estimated once from the
  noise-weighted mean of the planes and shared, unless ``PlaneOptions.estimate_every_plane``.
* ``compare_planes(grids, noises, significance=0.01) -> ThetaTest`` — the test: each sample
  measured in k ≥ 2 planes contributes Σ_k (V_k − V̄)²/σ_k² with V̄ the weighted mean and
  σ_k² = abs_k² + (rel_k·V̄)² from each plane's noise (Estimate.noise, i.e. estimated from the
  data unless given); the sum is χ² with Σ(k − 1) degrees of freedom if the planes agree.
  ``unchanged`` when its p-value ≥ ``significance``. Exact data (noise 0) get a numerical floor
  of 1e-9 of max V, so exact equality is "unchanged" and any real difference is not.
* ``assemble(planes: PlaneEstimates, *, tol=None, base=None, x_grid=None) -> Structure3D`` —
  register every plane's section on the others through their occluding vertices
  (Estimate.occluders_abs; profile vertices when a plane has too few) by a rigid 2-D offset in
  its own plane coordinates, then loft (estimation.structure3d). Each section's ``offset``,
  ``residual`` (RMS distance of its matched occluders from the common ones), ``matched`` and
  ``method`` are kept in ``Structure3D.sections``.
* ``match_points(A, B, tol) -> Match`` — the robust matcher (every pair a hypothesis, MSAC
  score, one-to-one assignment, least squares).
* ``reproduction(structure, planes) -> list[dict]`` — each plane's V from the flatland forward
  model of its placed section (and of its lofted, resampled section) against the input.
* ``PlaneEstimates.from_estimates(thetas, estimates, step_deg, grids=None)`` — for callers that
  estimated the planes themselves (a session).

Bad input raises estimation.errors.InputError with one line: planes with inconsistent grids
(different sets of attempted (phi_i, phi_r) pairs, angles off the step's grid, two planes at one
theta), a single plane asked to give a 3-D structure, a plane whose estimate has no profile.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2 as chi2_dist

from estimation import budget as work
from estimation.csvio import BrdfTable
from estimation.errors import InputError
from estimation.estimator import Estimate, EstimateOptions, estimate_profile
from estimation.faces import estimate_noise, half_vector_lines
from estimation.forward import visible_measure
from estimation.grid import GRID_TOL, check_step
from estimation.measured import MeasuredEstimate, MeasuredOptions, estimate_measured, sample_noise
from estimation.profile import Profile
from estimation.quantities import lambert_shape, quantity_factor, rms_slope
from estimation.structure3d import PlaneSection, Structure3D

#: Relative noise floor for exact data in the "unchanged with theta" test (float rounding).
EXACT_FLOOR = 1e-9


@dataclass
class PlaneOptions:
    """Knobs of :func:`estimate_planes`."""

    estimate: EstimateOptions | None = None  # passed to estimate_profile for every plane
    #: when given, every plane goes through estimation.measured.estimate_measured with these
    #: options instead (the pipeline of `estimate` on one plane: regime, noise, floor, scale,
    #: flags, work budget — each plane gets the whole budget, as alone)
    measured: MeasuredOptions | None = None
    #: processes that estimate planes side by side (measured path only; 1: in this process).
    #: Each plane's estimate is the same whatever the number (it counts its own work). They are
    #: spawned: a script that asks for more than one needs the ``if __name__ == "__main__":``
    #: guard of the multiprocessing documentation.
    jobs: int = 1
    significance: float = 0.01  # p-value below which the BRDF "changes with theta"
    estimate_every_plane: bool = False  # estimate each plane even when the BRDF is unchanged
    require_same_grid: bool = True  # every plane must have attempted the same (phi_i, phi_r)


@dataclass(frozen=True)
class ThetaTest:
    """Does the BRDF change with theta? χ² of the planes' differences against their noise."""

    unchanged: bool | None  # None: fewer than two planes or no common sample
    chi2: float
    dof: int
    p_value: float
    significance: float
    common_samples: int  # samples measured in at least two planes
    plane_reduced_chi2: dict[float, float]  # each plane against the weighted mean, χ²/dof
    noise: dict[float, tuple[float, float]]  # (abs, rel) used for each plane
    message: str

    def report(self) -> dict:
        return {
            "unchanged": self.unchanged,
            "chi2": self.chi2,
            "dof": self.dof,
            "reduced_chi2": self.chi2 / self.dof if self.dof else None,
            "p_value": self.p_value,
            "significance": self.significance,
            "common_samples": self.common_samples,
            "plane_reduced_chi2": {f"{k:g}": v for k, v in self.plane_reduced_chi2.items()},
            "noise": {f"{k:g}": {"abs": a, "rel": r} for k, (a, r) in self.noise.items()},
            "message": self.message,
        }


@dataclass
class PlaneEstimates:
    """The cross-section of every plane theta (sorted), with the grids they came from."""

    step_deg: float
    thetas: np.ndarray  # (K,) degrees, increasing
    estimates: list[Estimate]  # one per plane (the same object for all when shared)
    grids: np.ndarray | None  # (K, G, G) V per plane, NaN = not measured
    theta_test: ThetaTest
    shared: bool = False  # one cross-section stands for all planes
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    #: the measured-data estimates (PlaneOptions.measured), one per plane; None otherwise
    measured: list[MeasuredEstimate] | None = None
    #: the registration tolerance the estimates imply (length unit), when they set one
    tolerance: float | None = None
    #: the options of the measured-data estimates (their quantity and index of refraction)
    measured_options: MeasuredOptions | None = None

    @property
    def rough(self) -> bool:
        """Is any plane's estimate a statistical realisation (the rough regime)?"""
        return bool(self.measured) and any(m.regime == "rough" for m in self.measured)

    @classmethod
    def from_estimates(
        cls,
        thetas,
        estimates: list[Estimate],
        step_deg: float,
        grids: np.ndarray | None = None,
        significance: float = 0.01,
    ) -> PlaneEstimates:
        """Wrap estimates made elsewhere; the theta test is run when the grids are given."""
        th = np.asarray(thetas, dtype=float).ravel()
        if th.size != len(estimates):
            raise InputError(f"{th.size} plane angles for {len(estimates)} estimates")
        order = np.argsort(th, kind="stable")
        th = th[order]
        _check_thetas(th)
        ests = [estimates[k] for k in order]
        if grids is not None:
            grids = np.asarray(grids, dtype=float)[order]
            noises = [plane_noise(V, step_deg) for V in grids]
            test = compare_planes(grids, noises, significance, th)
        else:
            test = _no_test(th, "no grids given: the theta test was not run")
        return cls(float(step_deg), th, ests, grids, test)

    def estimate(self, theta_deg: float) -> Estimate:
        k = int(np.argmin(np.abs(self.thetas - theta_deg)))
        if abs(self.thetas[k] - theta_deg) > 1e-6:
            raise InputError(f"no plane theta={theta_deg:g} (planes: {_list(self.thetas)})")
        return self.estimates[k]

    def report(self) -> dict:
        if self.measured is not None:
            rows = [
                {"theta_deg": float(t), **_measured_report(m)}
                for t, m in zip(self.thetas, self.measured, strict=True)
            ]
        else:
            rows = [
                {"theta_deg": float(t), **_short_report(e)}
                for t, e in zip(self.thetas, self.estimates, strict=True)
            ]
        return {
            "step_deg": self.step_deg,
            "planes_deg": self.thetas.tolist(),
            "shared_cross_section": self.shared,
            "theta_test": self.theta_test.report(),
            "planes": rows,
            "notes": list(self.notes),
            "timings": work.timings_report(self.timings, sum(self.timings.values())),
        }


def _short_report(e: Estimate) -> dict:
    return {
        "facets_found": len(e.faces),
        "residual_max": e.residual_max,
        "residual_rms": e.residual_rms,
        "occluding_vertices": int(len(e.occluders_abs)),
        "noise_estimate": {"abs": e.noise[0], "rel": e.noise[1]},
    }


#: keys of a plane's measured-data report left out of the multi-plane report (bulk arrays)
_BULK = ("profile", "vertex_std", "timings")


def _measured_report(m: MeasuredEstimate) -> dict:
    """A plane's figures: everything `estimate` on that plane alone reports but the profile's
    coordinates, the vertex uncertainties and the machine-dependent timings."""
    rep = {k: v for k, v in m.report().items() if k not in _BULK}
    rep["facets_found"] = int(m.profile.n_facets)
    rep.setdefault("rms_slope", float(rms_slope(m.profile)))
    return rep


def _list(th) -> str:
    return ", ".join(f"{t:g}" for t in th)


def _check_thetas(th: np.ndarray) -> None:
    if th.size == 0:
        raise InputError("no plane")
    if not np.isfinite(th).all() or (th <= 0).any() or (th >= 180).any():
        raise InputError(f"plane angles theta must lie in 0..180 (open), got {_list(th)}")
    close = np.flatnonzero(np.diff(th) < 1e-6)
    if close.size:
        k = int(close[0])
        raise InputError(f"planes theta={th[k]:.9g} and {th[k + 1]:.9g} are one plane (too close)")


def _no_test(th, message: str) -> ThetaTest:
    return ThetaTest(None, float("nan"), 0, float("nan"), 0.01, 0, {}, {}, message)


# ---------------------------------------------------------------------------------------------
# Per-plane grids and the theta test


def plane_grids(table: BrdfTable, require_same_grid: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(thetas, grids)``: every plane of the table as a (G, G) V grid (NaN = not measured).

    Raises InputError when the planes' grids are inconsistent: an angle off the step's grid, two
    planes at one theta, or (``require_same_grid``) planes that attempted different pairs.
    """
    src = f"{table.source}: " if table.source else ""
    try:
        g = check_step(table.step_deg)
    except InputError as exc:
        raise InputError(f"{src}{exc}") from None
    th = np.unique(np.asarray(table.theta, dtype=float))
    _check_thetas(th)
    s = table.step_deg
    grids, attempted = [], []
    for t in th:
        p = table.plane(t)
        for name, a in (("phi_i", p.phi_i), ("phi_r", p.phi_r)):
            q = np.asarray(a, float) / s
            off = np.abs(q - np.rint(q)) > GRID_TOL * np.maximum(1.0, np.abs(q))
            out = (np.rint(q) < 1) | (np.rint(q) > g)
            if off.any() or out.any():
                bad = float(np.asarray(a)[np.argmax(off | out)])
                raise InputError(
                    f"{src}plane theta={t:g}: {name} = {bad:g}° is not on the {s:g}° grid "
                    f"(phi = {s:g}, {2 * s:g}, … < 180)"
                )
        i = np.rint(p.phi_i / s).astype(int) - 1
        j = np.rint(p.phi_r / s).astype(int) - 1
        att = np.zeros((g, g), bool)
        if np.any(att[i, j]) or len(set(zip(i.tolist(), j.tolist(), strict=True))) < i.size:
            raise InputError(f"{src}plane theta={t:g}: a (phi_i, phi_r) pair appears twice")
        att[i, j] = True
        grids.append(p.to_grid())
        attempted.append(att)
    if require_same_grid:
        for t, att in zip(th[1:], attempted[1:], strict=True):
            diff = att != attempted[0]
            if diff.any():
                a, b = np.argwhere(diff)[0]
                where = "attempted only in" if att[a, b] else "missing from"
                raise InputError(
                    f"{src}plane theta={t:g} has another grid than plane theta={th[0]:g} "
                    f"({int(att.sum())} pairs against {int(attempted[0].sum())}; "
                    f"(phi_i, phi_r) = ({(a + 1) * s:g}, {(b + 1) * s:g}) {where} it)"
                )
    return th, np.stack(grids)


def plane_noise(V: np.ndarray, step_deg: float, options: EstimateOptions | None = None):
    """The (abs, rel) noise σ of one measurement of V in one plane (given in ``options``, or
    estimated from the data by estimation.faces.estimate_noise: from reciprocity where both
    orders were measured, else from the faces' plateaus)."""
    opts = options or EstimateOptions()
    auto = None
    if opts.noise_abs is None or opts.noise_rel is None:
        auto = estimate_noise(V, half_vector_lines(V, step_deg))
    return (
        float(auto[0] if opts.noise_abs is None else opts.noise_abs),
        float(auto[1] if opts.noise_rel is None else opts.noise_rel),
    )


def compare_planes(grids, noises, significance: float = 0.01, thetas=None) -> ThetaTest:
    """χ² test of "the BRDF does not change with theta" (see the module docstring).

    ``grids``: (K, G, G) V per plane (NaN = not measured); ``noises``: K pairs (abs, rel).
    """
    V = np.asarray(grids, dtype=float)
    K = V.shape[0]
    th = np.arange(K, dtype=float) if thetas is None else np.asarray(thetas, float)
    noise = {float(t): (float(a), float(r)) for t, (a, r) in zip(th, noises, strict=True)}
    if K < 2:
        return _no_test(th, "one plane only: nothing to compare")
    finite = np.isfinite(V)
    top = float(np.nanmax(np.abs(V))) if finite.any() else 0.0
    ab = np.array([a for a, _ in noises], float)[:, None, None]
    rl = np.array([r for _, r in noises], float)[:, None, None]
    floor2 = (EXACT_FLOOR * top) ** 2
    # first pass: unweighted mean for the relative part, then the weighted mean
    count = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean0 = np.where(count > 0, np.nansum(V, axis=0) / np.maximum(count, 1), 0.0)
        var = ab**2 + (rl * mean0[None]) ** 2 + floor2
        w = np.where(finite, 1.0 / var, 0.0)
        mean = np.where(count > 0, np.nansum(np.where(finite, V, 0.0) * w, 0) / w.sum(0), 0.0)
        var = ab**2 + (rl * mean[None]) ** 2 + floor2
        terms = np.where(finite, (np.where(finite, V, 0.0) - mean[None]) ** 2 / var, 0.0)
    use = count >= 2
    terms = terms * use[None]
    dof = int(np.sum(count[use] - 1))
    if dof == 0:
        return _no_test(th, "no sample was measured in two planes: nothing to compare")
    stat = float(terms.sum())
    p = float(chi2_dist.sf(stat, dof))
    per = {}
    for k in range(K):
        n_k = int(np.sum(finite[k] & use))
        # each plane's share of the dof is n_k (K − 1)/K
        per[float(th[k])] = float(terms[k].sum() / max(n_k * (K - 1) / K, 1e-300)) if n_k else 0.0
    unchanged = p >= significance
    worst = max(per, key=per.get)
    if unchanged:
        msg = (
            f"the BRDF does not change with theta within the noise (chi2/dof = {stat / dof:.3g} "
            f"over {dof} dof, p = {p:.3g}): one cross-section stands for all {K} planes"
        )
    else:
        msg = (
            f"the BRDF changes with theta (chi2/dof = {stat / dof:.3g} over {dof} dof, "
            f"p = {p:.3g} < {significance:g}); most different: plane theta={worst:g} "
            f"(chi2/dof {per[worst]:.3g})"
        )
    return ThetaTest(
        bool(unchanged), stat, dof, p, float(significance), int(use.sum()), per, noise, msg
    )


def estimate_planes(table: BrdfTable, options: PlaneOptions | None = None) -> PlaneEstimates:
    """Estimate the cross-section of every plane theta of ``table`` and test whether the BRDF
    changes with theta. See the module docstring."""
    opts = options or PlaneOptions()
    if opts.measured is not None:
        return _estimate_planes_measured(table, opts)
    t0 = time.perf_counter()
    th, grids = plane_grids(table, opts.require_same_grid)
    step = float(table.step_deg)
    noises = [plane_noise(V, step, opts.estimate) for V in grids]
    test = compare_planes(grids, noises, opts.significance, th)
    timings = {"theta_test": time.perf_counter() - t0}
    notes = [test.message]
    src = f"{table.source}: " if table.source else ""

    def one(V, label):
        try:
            return estimate_profile(V, step, opts.estimate)
        except InputError as exc:
            raise InputError(f"{src}plane theta={label}: {exc}") from None

    t1 = time.perf_counter()
    shared = bool(test.unchanged) and not opts.estimate_every_plane
    if shared:
        V = _pooled(grids, noises)
        est = one(V, "all (pooled)")
        estimates = [est] * len(th)
        notes.append(f"one cross-section estimated from the mean of the {len(th)} planes")
    else:
        estimates = [one(V, f"{t:g}") for t, V in zip(th, grids, strict=True)]
    timings["estimates"] = time.perf_counter() - t1
    return PlaneEstimates(step, th, estimates, grids, test, shared, notes, timings)


#: the memory the multi-plane path may use (bytes): its size checks refuse more before allocating
MEMORY_CAP = 1 << 30


def check_planes_memory(n_planes: int, g: int, what: str = "") -> None:
    """Refuse K planes of (G, G) grids whose working copies (about 12 arrays of K·G² float64:
    the grids, their masks, the theta test's terms) would pass :data:`MEMORY_CAP`."""
    need = 12 * 8 * n_planes * g * g
    if need > MEMORY_CAP:
        raise InputError(
            f"{what}{n_planes} planes of a {g}×{g} grid need about {need / 2**30:.1f} GiB "
            f"(cap {MEMORY_CAP / 2**30:g} GiB): give fewer planes or a coarser grid step"
        )


def _estimate_planes_measured(table: BrdfTable, opts: PlaneOptions) -> PlaneEstimates:
    """Every plane through estimation.measured.estimate_measured (see PlaneOptions.measured)."""
    mo = opts.measured
    src = f"{table.source}: " if table.source else ""
    try:
        g = check_step(table.step_deg)
    except InputError as exc:
        raise InputError(f"{src}{exc}") from None
    check_planes_memory(int(np.unique(np.asarray(table.theta, float)).size), g, src)
    t0 = time.perf_counter()
    th, grids = plane_grids(table, opts.require_same_grid)
    step = float(table.step_deg)
    noises = []
    for y in grids:
        mask = np.isfinite(y)
        rel, ab = mo.noise if mo.noise is not None else sample_noise(np.where(mask, y, 0.0), mask)
        noises.append((float(ab), float(rel)))
    test = compare_planes(grids, noises, opts.significance, th)
    timings = {"theta_test": time.perf_counter() - t0}
    notes = [test.message]

    def one(y, label):
        try:
            return estimate_measured(y, step, mo)
        except InputError as exc:
            raise InputError(f"{src}plane theta={label}: {exc}") from None

    t1 = time.perf_counter()
    shared = bool(test.unchanged) and not opts.estimate_every_plane
    if shared:
        m = one(_pooled(grids, noises), "all (pooled)")
        ms = [m] * len(th)
        notes.append(f"one cross-section estimated from the mean of the {len(th)} planes")
    elif opts.jobs > 1 and len(th) > 1:
        ms = _estimate_in_processes(th, grids, step, mo, min(int(opts.jobs), len(th)), src)
    else:
        ms = [one(y, f"{t:g}") for t, y in zip(th, grids, strict=True)]
    timings["estimates"] = time.perf_counter() - t1
    cache: dict[int, tuple[Estimate, float | None]] = {}
    for m in ms:
        if id(m) not in cache:
            cache[id(m)] = _as_estimate(m)
    ests = [cache[id(m)][0] for m in ms]
    tols = [t for _, t in cache.values() if t is not None]
    for t, m in zip(th, ms, strict=True):
        for flag in m.flags:
            notes.append(f"plane theta={t:g}: {flag}")
        if shared:
            break
    return PlaneEstimates(
        step, th, ests, grids, test, shared, notes, timings, ms, max(tols) if tols else None, mo
    )


#: the most processes :func:`estimate_planes` starts (each holds ~0.3 GiB at a 1° grid: two
#: and the parent stay within MEMORY_CAP)
MAX_JOBS = 2


def _estimate_in_processes(th, grids, step, mo, jobs, src) -> list[MeasuredEstimate]:
    """The planes' estimates in ``jobs`` fresh processes (spawned, one BLAS thread), collected
    in plane order; a plane's InputError names it."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from common.blas import pin_blas

    jobs = max(1, min(int(jobs), MAX_JOBS))
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"), initializer=pin_blas) as ex:
        futures = [ex.submit(estimate_measured, y, step, mo) for y in grids]
        out = []
        for t, f in zip(th, futures, strict=True):
            try:
                out.append(f.result())
            except InputError as exc:
                raise InputError(f"{src}plane theta={t:g}: {exc}") from None
    return out


def _as_estimate(m: MeasuredEstimate) -> tuple[Estimate, float | None]:
    """The registration's view of a measured-data estimate: its output profile, and in the
    paper regime the occluders (and vertex uncertainties) carried into that profile's frame
    (translated to its first vertex; for a BRDF input scaled to unit width), with the
    registration tolerance they imply. A rough-regime estimate has no occluders."""
    prof = m.profile
    e = m.paper
    if m.regime == "paper" and e is not None and e.profile is not None:
        raw = e.profile
        f = prof.width / raw.width if raw.width > 0 else 1.0
        shift = np.array([raw.x[0], raw.z[0]])
        occ = (np.asarray(e.occluders_abs, float).reshape(-1, 2) - shift) * f
        vstd = e.vertex_std
        if vstd is not None and len(vstd) == prof.x.size:
            vstd = np.asarray(vstd, float) * f
        else:
            vstd = None
        scale = max(raw.width, float(np.ptp(raw.z)))
        tol = _tolerance([e], scale) * f
        return replace(e, profile=prof, occluders_abs=occ, vertex_std=vstd), tol
    rel, ab = m.noise
    r = m.report()
    est = section_estimate(
        prof,
        (float(ab), float(rel)),
        float(r.get("residual_max", float("nan"))),
        float(r.get("residual_rms", float("nan"))),
        list(m.notes),
    )
    return est, None


def section_estimate(
    profile: Profile,
    noise: tuple[float, float] = (0.0, 0.0),
    residual_max: float = float("nan"),
    residual_rms: float = float("nan"),
    notes: list[str] | None = None,
) -> Estimate:
    """An Estimate that holds only a cross-section (no faces, no occluders): what the assembly
    knows of a rough-regime plane, or of a section made elsewhere. ``noise``: (abs, rel)."""
    return Estimate(
        profile, [], (), np.zeros((0, 2)), 0, 0, False, 0, residual_max, residual_rms, None,
        noise, 0, 0, False, None, {}, list(notes or []),
    )  # fmt: skip


def _pooled(grids: np.ndarray, noises) -> np.ndarray:
    """Noise-weighted mean of the planes (NaN where no plane measured)."""
    finite = np.isfinite(grids)
    top = float(np.nanmax(np.abs(grids)))
    ab = np.array([max(a, EXACT_FLOOR * top) for a, _ in noises])[:, None, None]
    w = np.where(finite, 1.0 / ab**2, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.nansum(np.where(finite, grids, 0.0) * w, 0) / w.sum(0)
    out[~finite.any(axis=0)] = np.nan
    return out


# ---------------------------------------------------------------------------------------------
# Registration


@dataclass(frozen=True)
class Match:
    """A rigid 2-D offset taking point set A onto B: A[i] + offset ≈ B[j] for (i, j) in pairs."""

    offset: np.ndarray
    pairs: list[tuple[int, int]]
    rms: float  # RMS distance of the matched pairs after the offset
    ambiguous: bool  # another offset (beyond tol) matches as many points


#: at most this many (A, B) pairs: every pair is a hypothesis (the exhaustive search); more
#: and the k-d tree search (:func:`_match_kdtree`) runs, O((n + m) log m)
SMALL_PAIRS = 4096
#: hypotheses the k-d tree search scores (the best descriptor matches)
KD_HYPOTHESES = 64


def match_points(A, B, tol: float, method: str = "auto") -> Match:
    """Robust rigid-offset matching of two point sets (K, 2): ``A[i] + offset ≈ B[j]``.

    ``method``: ``"all-pairs"`` — every pair (i, j) is a hypothesis d = B[j] − A[i], each scored
    by MSAC (Σ_i min(dist_i², tol²), dist_i the distance from A[i] + d to its nearest B); the
    best (ties: the smaller |d|) is refined twice by a one-to-one assignment within tol
    (Hungarian) and d = mean(B[j] − A[i]) over the assigned pairs (least squares). O(n²m) time,
    O(nm) memory: for small sets. ``"kdtree"`` — the same score and refinement, but the
    hypotheses are the :data:`KD_HYPOTHESES` best matches of translation-invariant descriptors
    (each point's offsets to its two nearest neighbours in its own set) and distances come from
    a k-d tree (scipy.spatial.cKDTree, single-threaded), the one-to-one assignment greedy by
    distance (the Hungarian one when no two points compete): O((n + m) log m) time, O(n + m)
    memory. ``"auto"`` (default): all pairs up to :data:`SMALL_PAIRS` pairs, else the k-d tree.
    """
    A = np.asarray(A, float).reshape(-1, 2)
    B = np.asarray(B, float).reshape(-1, 2)
    if len(A) == 0 or len(B) == 0:
        return Match(np.zeros(2), [], float("nan"), False)
    if method == "auto":
        method = "all-pairs" if len(A) * len(B) <= SMALL_PAIRS else "kdtree"
    if method == "kdtree":
        return _match_kdtree(A, B, float(tol))
    if method != "all-pairs":
        raise InputError(f"unknown matching method {method!r} (auto, all-pairs, kdtree)")
    hyp = (B[None, :, :] - A[:, None, :]).reshape(-1, 2)  # (n·m, 2)
    scores = np.empty(len(hyp))
    inl = np.empty(len(hyp), dtype=np.int64)
    chunk = max(1, 2_000_000 // max(len(A) * len(B), 1))
    for h0 in range(0, len(hyp), chunk):
        d = hyp[h0 : h0 + chunk]
        moved = A[None, :, :] + d[:, None, :]  # (H, n, 2)
        dist = np.linalg.norm(moved[:, :, None, :] - B[None, None, :, :], axis=3).min(axis=2)
        scores[h0 : h0 + chunk] = np.minimum(dist, tol).__pow__(2).sum(axis=1)
        inl[h0 : h0 + chunk] = (dist <= tol).sum(axis=1)
    best_score = scores.min()
    near = np.flatnonzero(scores <= best_score + 1e-12 * max(tol, 1e-300) ** 2 * len(A))
    k = int(near[np.argmin(np.linalg.norm(hyp[near], axis=1))])
    offset = hyp[k].copy()
    pairs: list[tuple[int, int]] = []
    for _ in range(3):
        cost = np.linalg.norm(A[:, None, :] + offset - B[None, :, :], axis=2)
        big = np.where(cost <= tol, cost, 1e6 * (tol + cost.max() + 1.0))
        ri, ci = linear_sum_assignment(big)
        pairs = [(int(i), int(j)) for i, j in zip(ri, ci, strict=True) if cost[i, j] <= tol]
        if not pairs:
            break
        offset = _pairs_offset(A, B, pairs)
    rms = _pairs_rms(A, B, pairs, offset)
    far = np.linalg.norm(hyp - offset, axis=1) > 2 * tol
    ambiguous = bool(pairs) and bool(np.any(far & (inl >= len(pairs))))
    return Match(offset, pairs, rms, ambiguous)


def _descriptors(P: np.ndarray, tree) -> np.ndarray:
    """Each point's offsets to its two nearest other points (4 numbers, translation-invariant);
    zeros where the set has fewer points."""
    k = min(3, len(P))
    _, idx = tree.query(P, k=k)
    idx = np.asarray(idx).reshape(len(P), k)
    out = np.zeros((len(P), 4))
    for c in range(1, k):
        out[:, 2 * (c - 1) : 2 * c] = P[idx[:, c]] - P
    return out


def _one_to_one(A, B, tree_b, offset, tol) -> list[tuple[int, int]]:
    """Pairs (i, j) with |A[i] + offset − B[j]| ≤ tol, each B used once: A's nearest B, the
    closer A winning a contested B (ties: the lower index)."""
    dist, j = tree_b.query(A + offset, k=1, distance_upper_bound=tol * (1 + 1e-12))
    ok = np.isfinite(dist) & (dist <= tol)
    i = np.flatnonzero(ok)
    j, dist = j[ok], dist[ok]
    order = np.lexsort((i, dist))  # by distance, then index
    used: set[int] = set()
    pairs = []
    for k in order:
        jj = int(j[k])
        if jj not in used:
            used.add(jj)
            pairs.append((int(i[k]), jj))
    return sorted(pairs)


def _match_kdtree(A: np.ndarray, B: np.ndarray, tol: float) -> Match:
    from scipy.spatial import cKDTree

    ta, tb = cKDTree(A), cKDTree(B)
    da, db = _descriptors(A, ta), _descriptors(B, tb)
    dd, jb = cKDTree(db).query(da, k=1)
    order = np.lexsort((np.arange(len(A)), dd))[:KD_HYPOTHESES]
    hyp = B[jb[order]] - A[order]
    scores = np.empty(len(hyp))
    inl = np.empty(len(hyp), dtype=np.int64)
    for h, d in enumerate(hyp):
        dist, _ = tb.query(A + d, k=1)
        scores[h] = float(np.sum(np.minimum(dist, tol) ** 2))
        inl[h] = int(np.count_nonzero(dist <= tol))
    best = scores.min()
    near = np.flatnonzero(scores <= best + 1e-12 * max(tol, 1e-300) ** 2 * len(A))
    offset = hyp[int(near[np.argmin(np.hypot(hyp[near, 0], hyp[near, 1]))])].copy()
    pairs: list[tuple[int, int]] = []
    for _ in range(3):
        pairs = _one_to_one(A, B, tb, offset, tol)
        if not pairs:
            break
        offset = _pairs_offset(A, B, pairs)
    rms = _pairs_rms(A, B, pairs, offset)
    far = np.hypot(*(hyp - offset).T) > 2 * tol
    ambiguous = bool(pairs) and bool(np.any(far & (inl >= len(pairs))))
    return Match(offset, pairs, rms, ambiguous)


#: more points than this and :func:`dedupe` clusters with a k-d tree
DEDUPE_SMALL = 512


def dedupe(points, tol: float) -> np.ndarray:
    """Merge points closer than tol (greedy clusters in input order, mean position). Up to
    :data:`DEDUPE_SMALL` points each is compared with every cluster's mean; more, and each point
    joins the cluster of the first earlier point within tol (a k-d tree; O(n log n))."""
    P = np.asarray(points, float).reshape(-1, 2)
    if len(P) > DEDUPE_SMALL:
        from scipy.spatial import cKDTree

        label = np.full(len(P), -1, np.int64)
        tree = cKDTree(P)
        n_clusters = 0
        for i in range(len(P)):
            if label[i] >= 0:
                continue
            near = np.asarray(tree.query_ball_point(P[i], tol), np.int64)
            near = near[label[near] < 0]
            label[near] = n_clusters
            n_clusters += 1
        cnt = np.bincount(label, minlength=n_clusters).astype(float)
        return np.stack(
            [np.bincount(label, P[:, c], n_clusters) / cnt for c in range(2)], axis=1
        ).reshape(-1, 2)
    out: list[list[np.ndarray]] = []
    for p in P:
        for c in out:
            if float(np.hypot(*(np.mean(c, axis=0) - p))) <= tol:
                c.append(p)
                break
        else:
            out.append([p])
    return np.array([np.mean(c, axis=0) for c in out]).reshape(-1, 2)


class _Landmarks:
    """Common points (registered frame) with the members that define them."""

    def __init__(self) -> None:
        self.pos = np.zeros((0, 2))
        self.members: list[list[tuple[int, int]]] = []  # (plane, point index)
        self._flat = None

    def add(self, plane: int, pts: np.ndarray, offset: np.ndarray, pairs) -> None:
        self._flat = None
        matched = {i for i, _ in pairs}
        for i, j in pairs:
            self.members[j].append((plane, i))
        new = [i for i in range(len(pts)) if i not in matched]
        if new:
            self.pos = np.vstack([self.pos, pts[new] + offset])
            self.members += [[(plane, i)] for i in new]

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(landmark, plane, point index) of every member, and each landmark's member count."""
        if self._flat is None:
            self._flat = self._make_flat()
        return self._flat

    def _make_flat(self):
        lm = np.array([j for j, mem in enumerate(self.members) for _ in mem], np.int64)
        pl = np.array([p for mem in self.members for p, _ in mem], np.int64)
        ix = np.array([i for mem in self.members for _, i in mem], np.int64)
        return lm, pl, ix, np.bincount(lm, minlength=len(self.members))

    def residuals(self, k: int, pts: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Distances of plane k's members of shared landmarks from them."""
        lm, pl, ix, cnt = self.flat()
        sel = (pl == k) & (cnt[lm] > 1) if lm.size else np.zeros(0, bool)
        if not sel.any():
            return np.zeros(0)
        d = pts[ix[sel]] + offset - self.pos[lm[sel]]
        return np.hypot(d[:, 0], d[:, 1])


def _tolerance(ests: list[Estimate], scale: float) -> float:
    stds = [
        o.std
        for e in ests
        for f in e.faces
        for o in f.occluders
        if o.std is not None and np.isfinite(o.std)
    ]
    tol = 1e-6 * scale
    if stds:
        tol = max(tol, 3.0 * float(np.median(stds)))
    for e in ests:
        if e.vertex_std is not None and np.isfinite(e.vertex_std).all():
            tol = max(tol, 3.0 * float(np.median(np.abs(e.vertex_std))) * np.sqrt(2.0))
    return min(tol, 0.05 * scale)


def _vertices(e: Estimate) -> np.ndarray:
    return np.stack([e.profile.x, e.profile.z], axis=1)


def assemble(
    planes: PlaneEstimates,
    *,
    tol: float | None = None,
    base: float | None = None,
    x_grid=None,
) -> Structure3D:
    """Place the cross-sections of the planes so that their occluding vertices coincide (§3.6,
    fig. 7) and loft them into a 3-D structure.

    ``tol``: matching tolerance (length unit); default from the occluders' uncertainties
    (3 × median std, at least 1e-6 of the sections' size, at most 5 %). ``base``: if given, all
    sections are shifted in t (together) so that the lowest vertex has t = base (the absolute t,
    the distance from the x axis, is not known from a BRDF). ``x_grid``: the loft's x grid
    (default: the union of the sections' vertex x).
    """
    th = np.asarray(planes.thetas, float)
    if th.size < 2:
        one = f" (theta={th[0]:g})" if th.size else ""
        raise InputError(
            f"a 3-D structure needs cross-sections in at least two planes; got {th.size}{one}"
        )
    ests = planes.estimates
    for t, e in zip(th, ests, strict=True):
        if e.profile is None:
            raise InputError(f"plane theta={t:g}: the estimate has no cross-section")
    notes: list[str] = []
    K = th.size
    if planes.shared or all(e is ests[0] for e in ests):
        secs = [
            PlaneSection(
                float(t),
                ests[0].profile,
                np.zeros(2),
                np.asarray(ests[0].occluders_abs, float).reshape(-1, 2),
                0.0,
                len(ests[0].occluders_abs),
                "shared",
            )
            for t in th
        ]
        notes.append("one cross-section stands for every plane (the BRDF does not change)")
        return _finish(secs, base, x_grid, notes)

    scale = max(max(e.profile.width, float(np.ptp(e.profile.z))) for e in ests)
    if tol is None and planes.tolerance is not None:
        tol = min(planes.tolerance, 0.05 * scale)
    tol = _tolerance(ests, scale) if tol is None else float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise InputError(f"the matching tolerance must be positive, got {tol!r}")
    occ = [dedupe(e.occluders_abs, tol) for e in ests]
    verts = [_vertices(e) for e in ests]
    ref = max(range(K), key=lambda k: (len(occ[k]), -abs(th[k] - 90.0)))
    offsets = np.zeros((K, 2))
    method = ["none"] * K
    method[ref] = "reference"
    lm_occ, lm_vert = _Landmarks(), _Landmarks()
    lm_occ.add(ref, occ[ref], offsets[ref], [])
    lm_vert.add(ref, verts[ref], offsets[ref], [])
    occ_pairs: dict[int, list] = {ref: []}
    vert_pairs: dict[int, list] = {ref: []}
    for k in sorted(range(K), key=lambda k: (abs(th[k] - th[ref]), th[k])):
        if k == ref:
            continue
        m = match_points(occ[k], lm_occ.pos, tol)
        need = 1 if min(len(occ[k]), len(lm_occ.pos)) == 1 else 2
        if len(m.pairs) >= need:
            offsets[k], method[k] = m.offset, "occluders"
            if m.ambiguous:
                notes.append(
                    f"plane theta={th[k]:g}: another offset matches as many occluders "
                    "(the smaller offset was taken)"
                )
            if len(m.pairs) == 1:
                notes.append(f"plane theta={th[k]:g}: registered on one occluder only")
        else:
            mv = match_points(verts[k], lm_vert.pos, tol)
            if len(mv.pairs) >= 2:
                offsets[k], method[k] = mv.offset, "vertices"
                notes.append(
                    f"plane theta={th[k]:g}: too few common occluding vertices; registered on "
                    f"its profile vertices ({len(mv.pairs)} matched)"
                )
            else:
                notes.append(
                    f"plane theta={th[k]:g}: shares no occluding vertex or vertex with the "
                    "other planes; left unregistered (offset 0)"
                )
        mo = match_points(occ[k], lm_occ.pos - offsets[k], tol) if len(occ[k]) else m
        occ_pairs[k] = mo.pairs if method[k] != "none" else []
        lm_occ.add(k, occ[k], offsets[k], occ_pairs[k])
        mv2 = match_points(verts[k], lm_vert.pos - offsets[k], tol)
        vert_pairs[k] = mv2.pairs if method[k] != "none" else []
        lm_vert.add(k, verts[k], offsets[k], vert_pairs[k])
    _refine(offsets, ref, method, occ, lm_occ, verts, lm_vert)
    secs = []
    for k in range(K):
        use_v = method[k] == "vertices"
        lm, pts = (lm_vert, verts[k]) if use_v else (lm_occ, occ[k])
        d = lm.residuals(k, pts, offsets[k]) if len(pts) else np.zeros(0)
        res = float(np.sqrt(np.mean(np.square(d)))) if d.size else float("nan")
        p = ests[k].profile.translated(*offsets[k])
        secs.append(
            PlaneSection(
                float(th[k]),
                p,
                offsets[k].copy(),
                np.asarray(ests[k].occluders_abs, float).reshape(-1, 2) + offsets[k],
                res,
                len(d),
                method[k],
            )
        )
    notes.append(f"registered on plane theta={th[ref]:g} (most occluding vertices); tol {tol:.3g}")
    return _finish(secs, base, x_grid, notes)


def _refine(offsets, ref, method, occ, lm_occ, verts, lm_vert, iterations: int = 10) -> None:
    """Joint least squares of offsets and common points with the matches fixed (alternating:
    each common point the mean of its members, each offset the mean of its residual vectors).
    Flat arrays: O(members) a round."""
    sets = []
    for lm, pts in ((lm_occ, occ), (lm_vert, verts)):
        L, P, I, cnt = lm.flat()
        if L.size == 0:
            sets.append(None)
            continue
        base = np.concatenate([[0], np.cumsum([len(p) for p in pts])])
        allp = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in pts])
        sets.append((lm, L, P, allp[base[P] + I], cnt))
    for _ in range(iterations):
        for s in sets:
            if s is None:
                continue
            lm, L, P, X, cnt = s
            moved = X + offsets[P]
            n = len(lm.members)
            lm.pos = np.stack([np.bincount(L, moved[:, c], n) / cnt for c in range(2)], axis=1)
        for k in range(len(offsets)):
            if k == ref or method[k] in ("none", "reference"):
                continue
            s = sets[1] if method[k] == "vertices" else sets[0]
            if s is None:
                continue
            lm, L, P, X, cnt = s
            sel = (P == k) & (cnt[L] > 1)
            if sel.any():
                offsets[k] = np.mean(lm.pos[L[sel]] - X[sel], axis=0)


#: bytes the loft and its PLY text take per (plane × grid point): vertices, two triangles, their
#: corner and cross-product arrays (~400) and the ASCII lines of one vertex and two faces (~450)
LOFT_BYTES_PER_POINT = 850


def check_loft_memory(secs) -> None:
    """Refuse a loft whose mesh and PLY text would pass :data:`MEMORY_CAP` (its grid is at most
    the union of every section's vertices), before anything is allocated."""
    n = sum(int(s.profile.x.size) for s in secs) + 2
    need = LOFT_BYTES_PER_POINT * len(secs) * n
    if need > MEMORY_CAP:
        raise InputError(
            f"the loft of {len(secs)} sections on up to {n:,} grid points would need about "
            f"{need / 2**30:.1f} GiB (cap {MEMORY_CAP / 2**30:g} GiB): give fewer planes or a "
            "smaller --max-facets"
        )


def _finish(secs, base, x_grid, notes) -> Structure3D:
    check_loft_memory(secs)
    if base is not None:
        if not np.isfinite(base):
            raise InputError(f"base must be a finite height, got {base!r}")
        low = min(float(s.profile.z.min()) for s in secs)
        shift = float(base) - low
        secs = [
            replace(
                s,
                profile=s.profile.translated(0.0, shift),
                offset=s.offset + np.array([0.0, shift]),
                occluders=s.occluders + np.array([0.0, shift]),
            )
            for s in secs
        ]
    try:
        return Structure3D.from_sections(secs, x_grid, notes)
    except InputError as exc:
        lone = [f"{s.theta_deg:g}" for s in secs if s.method == "none"]
        if not lone:
            raise
        raise InputError(
            f"{exc} (plane(s) theta={', '.join(lone)} share no occluding vertex or vertex with "
            "the others and were left unregistered)"
        ) from None


# ---------------------------------------------------------------------------------------------
# Does the structure reproduce the planes' BRDF?


def reproduction(structure: Structure3D, planes: PlaneEstimates) -> list[dict]:
    """Per plane: max and RMS of V(placed section) − V(input), and the same for the lofted
    (resampled, x-clipped) section, over the measured samples; ``relative`` = max / max V."""
    if planes.grids is None:
        raise InputError("the plane estimates hold no grids to compare with")
    out = []
    for k, s in enumerate(structure.sections):
        i = int(np.argmin(np.abs(planes.thetas - s.theta_deg)))
        V = planes.grids[i]
        mask = np.isfinite(V)
        top = float(np.max(np.abs(V[mask])))
        row = {"theta_deg": s.theta_deg}
        for name, prof in (("section", s.profile), ("loft", structure.loft_profile(k))):
            r = (visible_measure(_plain(prof), planes.step_deg) - V)[mask]
            row[f"{name}_max"] = float(np.max(np.abs(r)))
            row[f"{name}_rms"] = float(np.sqrt(np.mean(r**2)))
        row["relative"] = row["section_max"] / top
        row["loft_relative"] = row["loft_max"] / top
        out.append(row)
    return out


def _plain(p: Profile) -> Profile:
    return Profile(p.x, p.z)


def reproduction_measured(structure: Structure3D, planes: PlaneEstimates) -> list[dict]:
    """:func:`reproduction` for measured-data estimates in any quantity: each placed section's
    and lofted section's model (the plane estimate's scale and floor, its quantity's map from V,
    estimation.quantities) against the plane's input, over its measured samples, in the input's
    units; ``relative`` = max |Δ| / max input. V input: the same as :func:`reproduction`."""
    mo = planes.measured_options
    if planes.measured is None or mo is None or mo.quantity == "visible":
        return reproduction(structure, planes)
    from estimation.grid import grid_angles
    from estimation.slope_law import profile_slope_law

    step = planes.step_deg
    phi = grid_angles(step)
    PI, PR = np.meshgrid(phi, phi, indexing="ij")
    q = mo.quantity
    lam = lambert_shape(q, PI, PR, step)
    out = []
    for k, s in enumerate(structure.sections):
        i = int(np.argmin(np.abs(planes.thetas - s.theta_deg)))
        y, m = planes.grids[i], planes.measured[i]
        mask = np.isfinite(y)
        top = float(np.max(np.abs(y[mask])))
        row = {"theta_deg": s.theta_deg}
        for name, prof in (("section", s.profile), ("loft", structure.loft_profile(k))):
            p = _plain(prof)
            law = profile_slope_law(p) if q == "brdf3d" else None
            K = quantity_factor(q, PI, PR, step, p.width, mo.ior, law=law)
            model = m.scale * K * visible_measure(p, step) + m.diffuse_albedo * lam
            r = (model - y)[mask]
            row[f"{name}_max"] = float(np.max(np.abs(r)))
            row[f"{name}_rms"] = float(np.sqrt(np.mean(r**2)))
        row["relative"] = row["section_max"] / top
        row["loft_relative"] = row["loft_max"] / top
        out.append(row)
    return out


def realise_planes(
    planes: PlaneEstimates,
    *,
    nodes: int | None = None,
    corr: float | None = None,
    seed: int = 0,
    iterations: int | None = None,
):
    """The 3-D structure of rough planes: a height field that realises the planes' estimated
    slope statistics (estimation.rough3d.realise; docs/assembly.md §7), not a loft of their
    unrelated random sections. Returns a structure3d.HeightFieldStructure."""
    from estimation import rough3d
    from estimation.structure3d import HeightFieldStructure

    th = np.asarray(planes.thetas, float)
    profiles = [e.profile for e in planes.estimates]
    if any(p is None for p in profiles):
        raise InputError("a plane's estimate has no cross-section")
    r = rough3d.realise(
        th,
        profiles,
        rough3d.DEFAULT_NODES if nodes is None else nodes,
        rough3d.DEFAULT_CORR if corr is None else corr,
        seed,
        rough3d.DEFAULT_ITERATIONS if iterations is None else iterations,
    )
    regimes = [m.regime for m in planes.measured] if planes.measured else []
    notes = [
        "the planes' estimates are statistical realisations (rough regime"
        + (f" in {sum(x == 'rough' for x in regimes)} of {len(regimes)} planes" if regimes else "")
        + "): the structure is a height field with their slope statistics, not a loft of their "
        "sections",
        "lateral scale: unit width (the BRDF fixes slopes, not lengths); the correlation length "
        f"({r.corr_nodes:g} nodes) is a choice, not an estimate",
    ]
    worst = max(r.planes, key=lambda x: abs(x["rms_slope_error"]))
    if abs(worst["rms_slope_error"]) > 0.1:
        notes.append(
            f"plane theta={worst['theta_deg']:g}: the realised rms slope "
            f"{worst['realised_rms_slope']:.4g} differs by {worst['rms_slope_error']:+.1%} from "
            f"the estimate's {worst['asked_rms_slope']:.4g} (the planes' statistics are not one "
            "surface's of this kind)"
        )
    return HeightFieldStructure(r.z, r.dx, r.dy, th, r.report(), notes)


def _pairs_offset(A: np.ndarray, B: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    """The mean offset B[j] − A[i] over the matched pairs (i, j)."""
    ii = np.array([p[0] for p in pairs])
    jj = np.array([p[1] for p in pairs])
    return np.mean(B[jj] - A[ii], axis=0)


def _pairs_rms(A: np.ndarray, B: np.ndarray, pairs: list[tuple[int, int]], offset) -> float:
    """The rms distance of the matched pairs after ``offset`` (NaN without pairs)."""
    if not pairs:
        return float("nan")
    ii = np.array([p[0] for p in pairs])
    jj = np.array([p[1] for p in pairs])
    return float(np.sqrt(np.mean(np.sum((A[ii] + offset - B[jj]) ** 2, axis=1))))
