"""The paper's estimator for one cross-section (§3.2–3.5), with a refinement stage beyond it.

Pipeline on a (G, G) grid of V indexed [phi_i, phi_r] (NaN = not measured):

1. main faces: d(h) = max V along each half vector (eq. 11)          — estimation.faces
2. shadow lengths d_m = d(h) − V on usable samples (eq. 12), grazing lines L_n (eqs. 13–14),
   their concurrency → occluding vertices (eqs. 15–16, §3.4.3)     — estimation.occluders
3. join the faces so every occluder lies on the profile (§3.5)        — estimation.join
4. confirm each join with the forward model; count the joins that reproduce V (ambiguity)
5. refinement (beyond the paper): least squares on facet lengths and normals, started from the
   paper's estimate, with an uncertainty for every vertex            — estimation.refine

Lengths are in the unit of V. See docs/estimator.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from estimation import budget as work
from estimation._kernels import max_abs_diff, residuals_of, slide_scan
from estimation.budget import WorkBudget
from estimation.errors import InputError
from estimation.faces import HalfVectorLine, estimate_noise, half_vector_lines
from estimation.forward import grid_directions, visible_measure
from estimation.grid import check_step, half_vector_bin
from estimation.join import JoinFace, JoinResult, vertices_of
from estimation.join import search_joins as _search_joins
from estimation.occluders import (
    GrazingLine,
    Occluder,
    fit_occluder,
    refine_alpha,
    segment_runs,
    successive_intersections,
)
from estimation.profile import Profile


@dataclass
class EstimateOptions:
    """Knobs of the estimator. Noise levels default to an estimate from the data itself."""

    noise_abs: float | None = None  # absolute noise of one measured sample of V (length unit)
    noise_rel: float | None = None  # relative noise of one measured sample of V
    refine: bool | None = None  # None: refine when the paper's estimate does not reproduce V
    # None: 64 for exact data, 512 with noise (the noise's tolerance lets many joins satisfy the
    # occluders, and the right one came after the 64th in 1 section in 20: docs/estimator.md §4)
    max_joins: int | None = None
    max_nodes: int = 100_000
    max_search_faces: int = 16  # above this many main faces, skip the join search
    uncertainty: bool = True
    # for the join search, annealing and refinement together: turned into counted work
    # (estimation.budget.WorkBudget), so the result does not depend on the clock
    time_budget_s: float = 30.0
    # the wall-clock outer guard (s; None: the time budget): only when it fires does the clock
    # stop the estimate, and the report says so (the experiment passes a looser one)
    guard_s: float | None = None


@dataclass
class FaceEstimate:
    m: int
    h_deg: float
    alpha_deg: float
    length: float
    n_samples: int
    occluders: list[Occluder] = field(default_factory=list)
    alpha_refined: bool = False
    right_hp: np.ndarray | None = None
    left_hp: np.ndarray | None = None
    partial: bool = False  # the maximum is reached at one sample only: maybe never fully seen


@dataclass
class Estimate:
    profile: Profile | None
    faces: list[FaceEstimate]
    order: tuple[int, ...]
    occluders_abs: np.ndarray  # (K, 2) occluding vertices in the profile's frame
    joins_found: int
    joins_reproducing: int
    search_exhausted: bool
    occluders_missed: int
    residual_max: float
    residual_rms: float
    V_model: np.ndarray | None
    noise: tuple[float, float]
    missing_samples: int
    total_samples: int
    refined: bool
    vertex_std: np.ndarray | None
    timings: dict[str, float]
    notes: list[str]
    faces_measured: list[FaceEstimate] = field(default_factory=list)  # before join/refinement
    # the work budget's report (estimation.budget.WorkBudget.report): units used, the limit,
    # whether the wall-clock guard fired
    work: dict = field(default_factory=dict)

    @property
    def guard_fired(self) -> bool:
        """Did the wall-clock outer guard stop the estimate (so the output may depend on load)?"""
        return bool(self.work.get("wall_clock_guard_fired", False))

    def report(self) -> dict:
        """A JSON-ready summary (the REPORT.json of `microbrdf estimate`)."""
        p = self.profile
        return {
            "facets_found": len(self.faces),
            "residual_max": self.residual_max,
            "residual_rms": self.residual_rms,
            "residual_units": "units of the input",
            "faces": [
                {
                    "h_deg": f.h_deg,
                    "alpha_deg": f.alpha_deg,
                    "alpha_refined_from_shadows": f.alpha_refined,
                    "length": f.length,
                    "samples": f.n_samples,
                    "occluders": [
                        {
                            "side": o.side,
                            "relative_to": "end vertex" if o.side == "right" else "start vertex",
                            "position": [float(o.rel[0]), float(o.rel[1])],
                            "lines": o.n_lines,
                            "phi_range_deg": list(o.phi_range),
                            "rms_line_distance": o.rms,
                        }
                        for o in f.occluders
                    ],
                }
                for f in self.faces
            ],
            "occluding_vertices": self.occluders_abs.tolist(),
            "join": {
                "order": list(self.order),
                "joins_satisfying_occluders": self.joins_found,
                "joins_reproducing_brdf": self.joins_reproducing,
                "ambiguous": self.joins_reproducing > 1,
                "search_exhausted": self.search_exhausted,
                "occluders_not_on_profile": self.occluders_missed,
            },
            "profile": None if p is None else {"x": p.x.tolist(), "z": p.z.tolist()},
            "vertex_std": None if self.vertex_std is None else self.vertex_std.tolist(),
            "refined": self.refined,
            "noise_estimate": {"abs": self.noise[0], "rel": self.noise[1]},
            "samples": {
                "measured": self.total_samples - self.missing_samples,
                "missing": self.missing_samples,
                "grid": self.total_samples,
            },
            "timings_s": self.timings,
            "work": self.work,
            "notes": self.notes,
        }


def _sigma_v(value, noise):
    floor, rel = noise
    return np.sqrt(floor**2 + (rel * np.asarray(value)) ** 2)


def _face_length(line: HalfVectorLine, noise) -> float:
    top = float(np.max(line.value))
    if noise[0] == 0 and noise[1] == 0:
        return top
    # noisy: the maximum is biased upward; average the samples within the noise of the top
    sig = float(_sigma_v(top, noise)) / np.sqrt(np.maximum(line.n_measurements.max(), 1))
    plateau = line.value[line.value >= top - 2.5 * sig]
    return float(np.mean(plateau))


def _grazing_lines(line: HalfVectorLine, L: float, tol_sigma: float):
    """Usable grazing lines of a face: same-side samples (certain) for each side, and
    opposite-side samples read as right-side shadows (``either``, resolved by the join).
    Each list in the order the join reads it (right and either by phi, left by −phi)."""
    a, b = line.phi_a, line.phi_b
    sigma = L - line.value
    use = (sigma > tol_sigma) & (sigma < L - tol_sigma)
    right = use & (b <= 90.0)
    left = use & ~right & (a >= 90.0)
    either = use & ~right & ~left

    def lines(sel, phi, key):
        idx = np.flatnonzero(sel)
        idx = idx[np.argsort(key[idx], kind="stable")]
        return [GrazingLine(float(phi[i]), float(sigma[i]), True) for i in idx]

    return lines(right, a, a), lines(left, b, -b), lines(either, a, a)


def _half_planes(line: HalfVectorLine, L: float, alpha: float, tol_sigma: float):
    """(sin, cos, u_B) rows for the right and left half-plane constraints of a face
    (estimation.join): certain grazing samples and the directions of fully lit pairs."""
    a, b = line.phi_a, line.phi_b
    sigma = L - line.value
    use = ~(sigma >= L - tol_sigma)
    lit = sigma <= tol_sigma
    s = np.where(lit, 0.0, sigma)
    right = use & ((b <= 90.0) | lit) & (a < 90.0)
    left = use & ((a >= 90.0) | lit) & (b > 90.0)

    def rows(sel, phi_deg, sign):
        if not sel.any():
            return np.zeros((0, 3))
        phi = np.radians(phi_deg[sel])
        uB = sign * s[sel] * np.cos(phi - np.radians(alpha))
        return np.stack([np.sin(phi), np.cos(phi), uB], axis=1)

    return rows(right, a, -1.0), rows(left, b, 1.0)


def _run_occluder(run, alpha, side, tol, store):
    q, res = fit_occluder(run, alpha, side)
    phi = np.radians([g.phi_deg for g in run])
    A = np.stack([np.sin(phi), -np.cos(phi)], 1)
    rms = float(np.sqrt(np.mean(res**2)))
    try:
        cov = np.linalg.inv(A.T @ A)
        std = float(np.sqrt(max(np.trace(cov), 0.0))) * max(rms, tol / 3)
    except np.linalg.LinAlgError:
        std = np.inf
    phis = [g.phi_deg for g in run]
    return Occluder(
        side=side,
        rel=q,
        n_lines=len(run),
        phi_range=(float(min(phis)), float(max(phis))),
        rms=rms,
        std=std,
        intersections=successive_intersections(run, alpha, side) if store else [],
    )


def _occluders_for(lines_by_side, alpha, tol, store_intersections=True):
    occ = []
    for side, lines in lines_by_side.items():
        if side == "either":
            for run in segment_runs(lines, alpha, "right", tol):
                o = _run_occluder(run, alpha, "right", tol, store_intersections)
                h = 2 * alpha
                mirrored = [GrazingLine(h - g.phi_deg, g.sigma, True) for g in run]
                o.side = "either"
                o.rel_alt = fit_occluder(mirrored, alpha, "left")[0]
                occ.append(o)
            continue
        for run in segment_runs(lines, alpha, side, tol):
            occ.append(_run_occluder(run, alpha, side, tol, store_intersections))
    return occ


def _refined_normals(occ, by_side, h_deg: float, half_bin: float, exact: bool):
    """(alpha, n_lines) from every first-pass run that fixes the normal inside the bin
    (estimation.occluders.refine_alpha). With exact data the run must be concurrent to rounding
    at that normal — a run that only looked concurrent under the bin's tolerance is not used —
    and opposite-side ("either") runs count too — with care: the left reading of a run is the
    mirror image of its right reading, so both are exactly concurrent, at alpha and at
    2h − alpha. Such a run fixes the normal only when the two agree (the normal on the bin
    centre) or when a same-side run picks one of them."""
    certain, mirrored_pairs = [], []
    rtol = 1e-7 if exact else None
    for o in occ:
        if o.side == "either" and not exact:
            continue
        run = [g for g in by_side[o.side] if o.phi_range[0] <= g.phi_deg <= o.phi_range[1]]
        if o.side != "either":
            a = refine_alpha(run, o.side, h_deg, half_bin, rtol=rtol)
            if a is not None:
                certain.append((a, o.n_lines))
            continue
        mirrored = [GrazingLine(2 * h_deg - g.phi_deg, g.sigma, True) for g in run]
        found = [
            a
            for lines, side in ((run, "right"), (mirrored, "left"))
            if (a := refine_alpha(lines, side, h_deg, half_bin, rtol=rtol)) is not None
        ]
        if len(found) == 2 and abs(found[0] - found[1]) <= 1e-6:
            certain.append((found[0], o.n_lines))
        elif found:
            mirrored_pairs.append((found, o.n_lines))
    out = list(certain)
    for found, n in mirrored_pairs:  # kept only where a same-side run agrees with one reading
        for a in found:
            if any(abs(a - c) <= 1e-6 for c, _ in certain):
                out.append((a, n))
    return out


def _consensus_normal(refined, exact: bool) -> float:
    """One normal from the runs' estimates: their weighted mean (noisy data), or with exact
    data the value that the most grazing lines agree on (to 1e-6°)."""
    a = np.array([x for x, _ in refined])
    w = np.array([n for _, n in refined], float)
    if not exact:
        return float(np.sum(a * w) / w.sum())
    support = [(w[np.abs(a - x) <= 1e-6].sum(), x) for x in a]
    return float(max(support)[1])


def extract_faces(
    V: np.ndarray, step_deg: float, noise, top: float, lines: list[HalfVectorLine] | None = None
) -> list[FaceEstimate]:
    """Steps 1–2: main faces and their occluders. ``lines``: V's half-vector lines, if the
    caller has them already (estimation.faces.half_vector_lines(V, step_deg))."""
    if lines is None:
        lines = half_vector_lines(V, step_deg)
    floor, rel = noise
    exact = floor == 0 and rel == 0
    threshold = 1e-9 * top if exact else max(6.0 * floor, 1e-3 * top)
    faces = []
    half_bin = step_deg / 4.0
    for line in lines:
        if line.value.size == 0 or np.max(line.value) <= threshold:
            continue
        L = _face_length(line, noise)
        sig = float(_sigma_v(L, noise))
        tol_sigma = 1e-9 * L if exact else 3.0 * sig
        right, left, either = _grazing_lines(line, L, tol_sigma)
        by_side = {"right": right, "left": left, "either": either}
        base_tol = 1e-9 * max(top, L) if exact else 3.0 * sig
        alpha = line.h_deg
        # first pass with the bin centre: the normal may be anywhere in the bin
        tol = base_tol + L * np.radians(half_bin)
        occ = _occluders_for(by_side, alpha, tol, False)
        refined = _refined_normals(occ, by_side, line.h_deg, half_bin, exact)
        if refined:
            alpha = _consensus_normal(refined, exact)
        if refined and not exact:
            occ2 = _occluders_for(by_side, alpha, base_tol, True)
            if sum(o.n_lines for o in occ2) < sum(o.n_lines for o in occ):
                # the refined normal explains fewer grazing lines than the bin centre did: the
                # first pass merged lines of different occluders; keep the centre
                refined, alpha = [], line.h_deg
        tol = base_tol + (0.0 if refined else L * np.radians(half_bin))
        occ = _occluders_for(by_side, alpha, tol, True)
        rhp, lhp = _half_planes(line, L, alpha, tol_sigma)
        partial = int(np.sum(line.value >= L - (tol_sigma if exact else sig))) < 2
        faces.append(
            FaceEstimate(
                line.m,
                line.h_deg,
                alpha,
                L,
                int(line.value.size),
                occ,
                bool(refined),
                rhp,
                lhp,
                partial,
            )
        )
    return faces


def rough_pieces(d: np.ndarray, min_pieces: int = 2, quantile: float = 25.0) -> np.ndarray:
    """How many pieces each main face of length ``d`` (length unit) becomes on the rough-surface
    path: at least ``min_pieces``, and about one per ``quantile``-th percentile of the face
    lengths. On a real surface a bin's d(h) is the sum of several facets (on the stylus profile
    xy-1, 21 horizontal facets make one face 12× the median), and a face that long cannot cast
    or receive the shadows of 21 separate facets; two pieces for the rest keep a face free to
    be apart from its twin (docs/estimator.md §5)."""
    ell = float(np.percentile(d, quantile))
    return np.maximum(min_pieces, np.rint(d / ell)).astype(int)


def _vectors(faces):
    a = np.radians([f.alpha_deg for f in faces])
    L = np.array([f.length for f in faces])
    return np.stack([L * np.sin(a), -L * np.cos(a)], axis=1)


def _residual(Vm, V, mask):
    # the full grid (exact experiment data) needs no gather: the same values in the same order
    r = (Vm - V).ravel() if mask.all() else (Vm - V)[mask]
    return float(np.max(np.abs(r))) if r.size else 0.0, float(np.sqrt(np.mean(r**2)))


def join_faces(faces: list[FaceEstimate], noise, step_deg: float) -> list[JoinFace]:
    """The join search's view of the main faces (estimation.join.JoinFace): vectors, occluders,
    half-planes and each face's tolerance in length units. ``noise``: (absolute, relative) of
    one sample of V; ``step_deg``: the grid step in degrees."""
    vectors = _vectors(faces)
    scale = float(np.sum([f.length for f in faces]))
    half_bin = np.radians(step_deg / 4.0)
    # an occluder and the vertex it must meet are joined through other faces, each vector
    # known to its length's noise and, unless shadows refined it, its normal's half bin: every
    # face's tolerance carries the whole chain's error, not only its own
    chain = float(
        np.sum(
            [
                3.0 * float(_sigma_v(f.length, noise))
                + (0.0 if f.alpha_refined else f.length * half_bin)
                for f in faces
            ]
        )
    )
    jfaces = []
    for f, w in zip(faces, vectors, strict=True):
        jfaces.append(
            JoinFace(
                vector=w,
                right=tuple(o.rel for o in f.occluders if o.side == "right"),
                left=tuple(o.rel for o in f.occluders if o.side == "left"),
                either=tuple((o.rel, o.rel_alt) for o in f.occluders if o.side == "either"),
                right_hp=f.right_hp,
                left_hp=f.left_hp,
                partial=f.partial,
                tol=max(1e-7 * scale, 3 * max((o.std for o in f.occluders), default=0.0)) + chain,
            )
        )
    return jfaces


def search_joins(budget: WorkBudget, stop: float, faces, max_joins, max_nodes, **kw) -> JoinResult:
    """The join search (estimation.join.search_joins) inside the work budget: its node budget is
    the smaller of ``max_nodes`` and what the work left until the level ``stop`` (units) buys,
    so where it stops is counted, never timed. The wall-clock guard is its deadline (an outer
    guard only); the nodes visited are charged."""
    nodes = int(min(max_nodes, max(0.0, (stop - budget.used) / work.NODE_UNITS)))
    res = _search_joins(faces, max_joins, nodes, deadline=budget.guard_at, **kw)
    budget.charge(res.nodes * work.NODE_UNITS)
    if not res.exhausted:
        budget.guard()  # remembered if the deadline was the guard's
    return res


def estimate_profile(
    V: np.ndarray, step_deg: float, options: EstimateOptions | None = None
) -> Estimate:
    """Estimate a cross-section from V on the grid of step ``step_deg`` (degrees).

    Deterministic: every stop counts work (estimation.budget) from ``options.time_budget_s``;
    the wall clock stops the estimate only when its outer guard (``options.guard_s``, default
    the time budget) fires, and the estimate's ``work`` report and notes then say so."""
    opts = options or EstimateOptions()
    budget = WorkBudget(float(opts.time_budget_s), opts.guard_s)
    with work.active(budget):
        est = _estimate(V, step_deg, opts, budget)
    est.work = budget.report()
    if budget.guard_fired:
        after = budget.seconds if budget.guard_s is None else budget.guard_s
        est.notes.append(
            f"the wall-clock guard fired after {after:g} s (machine "
            "slow or loaded): the estimate stopped early and may differ from run to run"
        )
    return est


def _estimate(V: np.ndarray, step_deg: float, opts: EstimateOptions, budget: WorkBudget):
    t0 = time.perf_counter()
    g = check_step(step_deg)
    V = np.asarray(V, dtype=float)
    if V.shape != (g, g):
        raise InputError(f"V has shape {V.shape}, the {step_deg:g}° grid needs ({g}, {g})")
    mask = np.isfinite(V)
    if not mask.any():
        raise InputError("no measured sample")
    top = float(np.nanmax(V))
    if not top > 0:
        raise InputError("every measured value is zero or negative")
    notes: list[str] = []
    lines = half_vector_lines(V, step_deg)
    auto = estimate_noise(V, lines)  # of one sample, like the options
    noise = (
        auto[0] if opts.noise_abs is None else opts.noise_abs,
        auto[1] if opts.noise_rel is None else opts.noise_rel,
    )
    if noise[0] < 1e-12 * top:
        noise = (0.0, noise[1])
    if noise[1] < 1e-10:
        noise = (noise[0], 0.0)
    exact = noise == (0.0, 0.0)
    if opts.max_joins is None:
        opts = replace(opts, max_joins=64 if exact else 512)
    timings = {}
    faces = extract_faces(V, step_deg, noise, top, lines)
    measured = [replace(f) for f in faces]  # as extracted; the join and refinement change faces
    budget.split("faces_and_occluders")
    timings["faces_and_occluders"] = time.perf_counter() - t0
    missing = int(g * g - mask.sum())
    if not faces:
        raise InputError("no main face: every half vector is below the noise")

    vectors = _vectors(faces)
    scale = float(np.sum([f.length for f in faces]))
    jfaces = join_faces(faces, noise, step_deg)
    t1 = time.perf_counter()
    n_occ = sum(len(f.occluders) for f in faces)
    result = JoinResult([], [], 0, True)
    misses = 0
    join_stop = budget.mark(0.3)
    many = len(faces) > opts.max_search_faces
    if many:
        # a rough surface: no join search can finish, and one facet per bin is too coarse —
        # split every face into pieces and search orders on V directly (estimation.anneal)
        n_main = len(faces)
        pieces = rough_pieces(np.array([f.length for f in faces]))
        faces = [
            replace(f, length=f.length / k, occluders=[])
            for f, k in zip(faces, pieces, strict=True)
            for _ in range(k)
        ]
        vectors = _vectors(faces)
        notes.append(
            f"{n_main} main faces: too many for the join search; split into {len(faces)} pieces "
            "and ordered on V by annealing"
        )
    for misses in range(0, 0 if many else n_occ + 1):
        result = search_joins(
            budget, join_stop, jfaces, opts.max_joins, opts.max_nodes, allow_misses=misses
        )
        if result.orders or budget.past(join_stop):
            break
        if exact:
            # a facet the light never reaches leaves a hole in the chain: allow fillers
            result = search_joins(
                budget,
                join_stop,
                jfaces,
                opts.max_joins,
                opts.max_nodes,
                allow_misses=misses,
                max_gaps=2,
            )
            if result.orders:
                break
    if not result.orders:
        # nothing satisfies the occluders within the budget: start from a zigzag that alternates
        # descending and ascending faces (shadows like a rough surface's), then search on V
        order0 = _zigzag(faces)
        result.orders = [order0]
        result.extensions = [tuple(0.0 for _ in faces)]
        result.vertices = [vertices_of(order0, vectors)]
        if not many:
            notes.append("the join search found no order within its budget")
    if misses:
        notes.append(_misses_note(misses))
    budget.split("join_search")
    timings["join_search"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    # a join "reproduces V" within the noise: σ of one sample, with a margin of √2 where both
    # orders were measured (the faces and occluders come from their average, and the margin
    # accepted the right join more often in the noisy experiment: docs/estimator.md §4)
    raw = np.where(mask & mask.T, np.sqrt(2.0), 1.0)
    sig_all = (_sigma_v(np.where(mask, V, 0.0), noise) * raw)[mask]
    tol_max = 1e-6 * top if exact else 4.0 * float(np.max(sig_all))
    candidates = []
    reproducing = 0
    seen: list[np.ndarray] = []
    for order, ext, verts in zip(result.orders, result.extensions, result.vertices, strict=True):
        if any(
            v.shape == verts.shape and np.allclose(v, verts, rtol=0, atol=1e-12 * scale)
            for v in seen
        ):
            continue  # the same profile reached through another search option
        seen.append(verts)
        prof = Profile(verts[:, 0], verts[:, 1])
        Vm = visible_measure(prof, step_deg)
        rmax, rrms = _residual(Vm, V, mask)
        ok = rmax <= tol_max if exact else rrms <= 1.5 * float(np.sqrt(np.mean(sig_all**2)))
        reproducing += ok
        candidates.append((rrms, rmax, order, prof, Vm, ext))
    if not exact and not reproducing and not many and not budget.past(join_stop):
        # with noise the search tries fillers only now: no join without one fits V within the
        # noise, so a facet the light never reaches may be what is missing
        for gap_misses in range(0, min(n_occ, 2) + 1):
            gap_result = search_joins(
                budget,
                join_stop,
                jfaces,
                opts.max_joins,
                opts.max_nodes,
                allow_misses=gap_misses,
                max_gaps=2,
            )
            if gap_result.orders:
                break
        for order, ext, verts in zip(
            gap_result.orders, gap_result.extensions, gap_result.vertices, strict=True
        ):
            if verts.shape[0] == len(faces) + 1:
                continue  # no filler: already among the candidates
            if budget.exhausted(0.5):
                break  # each relaxation costs ~300 forward models: the rest is out of budget
            prof = Profile(verts[:, 0], verts[:, 1])
            trial_faces = [replace(f, length=f.length + ext[k]) for k, f in enumerate(faces)]
            prof, Vm = _relax_fillers(prof, trial_faces, order, V, mask, step_deg, ext)
            rmax, rrms = _residual(Vm, V, mask)
            candidates.append((rrms, rmax, order, prof, Vm, ext))
    candidates.sort(key=lambda c: c[0])
    budget.split("confirm")
    timings["confirm"] = time.perf_counter() - t2
    rrms, rmax, order, prof, Vm, ext = candidates[0]
    refined = False
    vstd = None
    if exact and rmax > tol_max and not many:
        # normals off their bins' centres: no join is exact before refinement, and the best one
        # before it need not be the best after: refine the leading few and keep the best
        from estimation.refine import refine_profile

        t5 = time.perf_counter()
        start = [(f.length, f.alpha_deg) for f in faces]
        for _, _, c_order, c_prof, _, c_ext in candidates[:4]:
            if budget.exhausted(0.5):
                continue
            trial = [
                replace(f, length=start[k][0] + c_ext[k], alpha_deg=start[k][1])
                for k, f in enumerate(faces)
            ]
            if c_prof.n_facets > len(faces):
                # fillers: relaxed first (their depth), then refined with the faces — unless
                # the relaxed join already reproduces V
                c_prof, c_Vm = _relax_fillers(c_prof, trial, c_order, V, mask, step_deg, c_ext)
                r_max, r_rrms = _residual(c_Vm, V, mask)
                if r_max <= tol_max:
                    rrms, rmax, order, prof, Vm, ext = r_rrms, r_max, c_order, c_prof, c_Vm, c_ext
                    for k, f in enumerate(faces):
                        f.length, f.alpha_deg = start[k]
                    refined = False
                    break
            items, pos = _refine_items(c_prof, trial, c_order, step_deg)
            fit = refine_profile(
                V,
                step_deg,
                items,
                noise,
                uncertainty=False,
                max_nfev=12,
                stop=0.5 * budget.limit,
                hold_known=exact and not many,
            )
            f_max, f_rrms = _residual(fit.V_model, V, mask)
            if f_rrms < rrms:
                rrms, rmax, order, prof, Vm, ext = (
                    f_rrms,
                    f_max,
                    c_order,
                    fit.profile,
                    fit.V_model,
                    c_ext,
                )
                for k, f in enumerate(c_order):
                    faces[f].length = float(fit.lengths[pos[k]]) - c_ext[f]
                    faces[f].alpha_deg = float(fit.alphas[pos[k]])
                refined = True
            if rmax <= tol_max:
                break
        budget.split("refine_candidates")
        timings["refine_candidates"] = time.perf_counter() - t5
    if (
        exact
        and rmax > tol_max
        and not many
        and any(c[3].n_facets > len(faces) for c in candidates)
    ):
        t6 = time.perf_counter()
        hit = _second_chance(
            candidates,
            seen,
            jfaces,
            measured,
            misses,
            V,
            mask,
            step_deg,
            tol_max,
            scale,
            opts,
            budget,
        )
        if hit is not None:
            hit, hit_misses = hit
            # the measured faces again (the refinement above changed them for another join)
            for f, m in zip(faces, measured, strict=True):
                f.length, f.alpha_deg = m.length, m.alpha_deg
            rrms, rmax, order, prof, Vm, ext = hit
            if hit_misses is not None and hit_misses != misses:
                notes[:] = [x for x in notes if x != _misses_note(misses)]
                misses = hit_misses
                if misses:
                    notes.append(_misses_note(misses))
            reproducing += 1
            refined = False
        budget.split("second_chance")
        timings["second_chance"] = time.perf_counter() - t6
    measured_lengths = [f.length for f in faces]
    for k, dk in enumerate(ext):
        faces[k].length += dk
    if rmax > tol_max and not fillers_in(prof, faces) and len(faces) > 2:
        # the occluders did not pin a join that reproduces V: search orders on V itself
        from estimation.anneal import anneal_order, anneal_steps

        t4 = time.perf_counter()
        # with exact data the occluders leave few orders to anneal over (it rescued 2 of 3000
        # noise-free sections, and spent 2 s on each of 5 it did not): a tenth of the budget
        share = 0.1 if exact and not many else 0.4
        units = min(budget.left(0.75), share * budget.limit)
        steps = anneal_steps(units, len(vectors), g)
        new_order, _, steps = anneal_order(vectors, V, step_deg, order, steps)
        verts = vertices_of(new_order, vectors)
        cand = Profile(verts[:, 0], verts[:, 1])
        Vc = visible_measure(cand, step_deg)
        cmax, crms = _residual(Vc, V, mask)
        if crms < rrms:
            order, prof, Vm, rmax, rrms = new_order, cand, Vc, cmax, crms
            notes.append(f"order searched on V by simulated annealing ({steps} steps)")
        budget.split("anneal")
        timings["anneal"] = time.perf_counter() - t4
    need_refine = opts.refine if opts.refine is not None else (rmax > tol_max or not exact)
    if refined and rmax <= tol_max:
        need_refine = False
    fillers = prof.n_facets > len(faces)
    if fillers and rmax > tol_max:
        prof, Vm = _relax_fillers(prof, faces, order, V, mask, step_deg, ext)
        rmax, rrms = _residual(Vm, V, mask)
    if exact and fillers and rmax > tol_max and not budget.exhausted(0.6):
        # the filler did not close the residual: maybe it stood in for an occluder that a normal
        # known only to its bin put slightly off. Try the joins with one more missed occluder and
        # no filler, each refined, and keep the best if it fits V better
        alt = _joins_without_fillers(
            jfaces,
            faces,
            measured_lengths,
            misses + 1,
            V,
            mask,
            step_deg,
            noise,
            opts,
            budget,
            tol_max,
        )
        if alt is not None and alt[0] < rmax:
            rmax, rrms, order, prof, Vm, lengths, alphas = alt
            for k, f in enumerate(order):
                faces[f].length = float(lengths[k])
                faces[f].alpha_deg = float(alphas[k])
            fillers = False
            refined = True
            notes.append("a join with one more missed occluder and no filler fits V better")
            if rmax <= tol_max and opts.refine is None:
                need_refine = False  # it reproduces V: refining it only wanders (section 2754)
    if exact and fillers and rmax <= tol_max:
        # the simplest profile that reproduces V: the faces in the same order without the
        # fillers, if that reproduces V too (section 1366 of the experiment: the true profile and
        # three trailing fillers that no light reaches, put there for an occluder that is none)
        v = vertices_of(order, _vectors(faces))
        plain = Profile(v[:, 0], v[:, 1])
        Vp = visible_measure(plain, step_deg)
        p_max, p_rms = _residual(Vp, V, mask)
        if p_max <= tol_max:
            prof, Vm, rmax, rrms, fillers = plain, Vp, p_max, p_rms, False
            notes.append("the faces alone reproduce V: the fillers the join had are dropped")
    if fillers:
        notes.append(
            f"{prof.n_facets - len(faces)} filler facet(s) where the light never reaches "
            "(no main face shows them)"
        )
    if need_refine and (not fillers or rmax > tol_max):
        from estimation.refine import refine_profile

        t3 = time.perf_counter()
        items, pos = _refine_items(prof, faces, order, step_deg)
        fit = refine_profile(
            V,
            step_deg,
            items,
            noise,
            uncertainty=opts.uncertainty,
            stop=budget.limit,
            hold_known=exact and not many,
        )
        if fit.rms < rrms:
            prof, Vm = fit.profile, fit.V_model
            rmax, rrms = _residual(Vm, V, mask)
            refined = True
            vstd = fit.vertex_std
            for k, f in enumerate(order):
                faces[f].length = float(fit.lengths[pos[k]])
                faces[f].alpha_deg = float(fit.alphas[pos[k]])
        budget.split("refine")
        timings["refine"] = time.perf_counter() - t3
    occ_abs = _absolute_occluders(
        faces,
        order,
        prof,
        step_deg,
        [f.length for f in measured] if len(measured) == len(faces) else None,
    )
    budget.split("total")
    timings["total"] = time.perf_counter() - t0
    if reproducing > 1:
        notes.append(f"{reproducing} joins reproduce V: the BRDF does not decide between them")
    return Estimate(
        profile=prof,
        faces=faces,
        order=tuple(order),
        occluders_abs=occ_abs,
        joins_found=len(candidates),
        joins_reproducing=int(reproducing),
        search_exhausted=result.exhausted,
        occluders_missed=misses,
        residual_max=rmax,
        residual_rms=rrms,
        V_model=Vm,
        noise=noise,
        missing_samples=missing,
        total_samples=g * g,
        refined=refined,
        vertex_std=vstd,
        timings=timings,
        notes=notes,
        faces_measured=measured,
    )


def _misses_note(misses: int) -> str:
    return (
        f"{misses} occluding vertex/vertices lie on no join of the main faces "
        "(a facet the light never reaches, or noise)"
    )


def _second_chance(
    candidates, seen, jfaces, measured, misses, V, mask, step_deg, tol_max, scale, opts, budget
):
    """When no join reproduces V after the leading few were refined (exact data, fillers among
    the joins; at most half the time budget more): (1) every join with fillers, its fillers
    relaxed first (_relax_fillers) — ranked before, the right join came 27th of 64 in one
    section, and only the first four are refined; (2) a second
    search in which the left readings of "either" occluders also place fillers, extensions and
    open faces' ends (not in the first: those options tripled the nodes of some searches that
    did not need them), no filler, one, then two (with two the joins are many more and filled
    the cap first). Returns (the first candidate that reproduces V, its unmet occluders if it
    came from the second search, else None), or None."""
    n = len(measured)
    found_misses: dict[int, int] = {}  # candidate index -> unmet occluders (second search)

    def relax(first: int, stop: float):
        for i in sorted(range(first, len(candidates)), key=lambda i: candidates[i][0]):
            c_rrms, _, c_order, c_prof, _, c_ext = candidates[i]
            if c_prof.n_facets <= n:
                continue
            if budget.past(stop):
                break
            trial = [replace(f, length=f.length + c_ext[k]) for k, f in enumerate(measured)]
            r_prof, r_Vm = _relax_fillers(c_prof, trial, c_order, V, mask, step_deg, c_ext)
            r_max, r_rrms = _residual(r_Vm, V, mask)
            if r_rrms < c_rrms:
                candidates[i] = (r_rrms, r_max, c_order, r_prof, r_Vm, c_ext)
            if r_max <= tol_max:
                return candidates[i], found_misses.get(i)
        return None

    hit = relax(0, budget.mark(0.15))
    if hit is not None:
        return hit
    stop = budget.mark(0.2)
    first = len(candidates)
    for e_misses in range(0, misses + 1):
        found = False
        for gaps in (0, 1, 2):
            more = search_joins(
                budget,
                stop,
                jfaces,
                opts.max_joins,
                opts.max_nodes,
                allow_misses=e_misses,
                max_gaps=gaps,
                min_gaps=gaps,
                either_left=True,
            )
            for order, ext, verts, j_miss in zip(
                more.orders, more.extensions, more.vertices, more.misses, strict=True
            ):
                if any(
                    v.shape == verts.shape and np.allclose(v, verts, rtol=0, atol=1e-12 * scale)
                    for v in seen
                ):
                    continue
                seen.append(verts)
                found = True
                prof = Profile(verts[:, 0], verts[:, 1])
                Vm = visible_measure(prof, step_deg)
                rmax, rrms = _residual(Vm, V, mask)
                candidates.append((rrms, rmax, order, prof, Vm, ext))
                found_misses[len(candidates) - 1] = j_miss
                if rmax <= tol_max:
                    return candidates[-1], j_miss
        if found or budget.past(stop):
            break
    return relax(first, budget.mark(0.15))


def _joins_without_fillers(
    jfaces, faces, lengths0, misses, V, mask, step_deg, noise, opts, budget, tol_max
):
    """Best join (no fillers) allowing ``misses`` unmet occluders, refined or as the search gave
    it: (rmax, rrms, order, profile, V_model, lengths, alphas) or None. A join that reproduces V
    as found (max residual ≤ ``tol_max``) is taken unrefined: with exact data the right join
    matches V to rounding, and refining it only wanders along what V does not fix (section 2754
    of the experiment: a normal moved 0.0008° off its bin centre, the residual 1.1e-14 → 6e-15,
    a vertex 1.5e-6 of the width off)."""
    from estimation.refine import refine_profile

    stop = 0.75 * budget.limit
    res = search_joins(budget, stop, jfaces, opts.max_joins, opts.max_nodes, allow_misses=misses)
    ranked = []
    for order, ext, verts in zip(res.orders, res.extensions, res.vertices, strict=True):
        if verts.shape[0] != len(faces) + 1:
            continue
        prof = Profile(verts[:, 0], verts[:, 1])
        Vm = visible_measure(prof, step_deg)
        rmax, rrms = _residual(Vm, V, mask)
        ranked.append((rrms, rmax, order, ext, prof, Vm))
    ranked.sort(key=lambda c: c[0])
    best = None
    for rrms, rmax, order, _, prof, Vm in ranked:
        if rmax <= tol_max:
            return rmax, rrms, order, prof, Vm, prof.lengths, prof.alpha_deg
    for _, _, order, ext, _, _ in ranked[:4]:
        if budget.past(stop):
            break
        trial = [replace(faces[k], length=lengths0[k] + ext[k]) for k in order]
        fit = refine_profile(
            V,
            step_deg,
            trial,
            noise,
            uncertainty=False,
            max_nfev=30,
            stop=stop,
            hold_known=noise == (0.0, 0.0),
        )
        rmax, rrms = _residual(fit.V_model, V, mask)
        if best is None or rmax < best[0]:
            best = (rmax, rrms, order, fit.profile, fit.V_model, fit.lengths, fit.alphas)
    return best


def _zigzag(faces) -> tuple[int, ...]:
    """Alternate descending (alpha <= 90°) and ascending faces, steepest first."""
    desc = sorted((k for k, f in enumerate(faces) if f.alpha_deg <= 90), key=lambda k: faces[k].m)
    asc = sorted((k for k, f in enumerate(faces) if f.alpha_deg > 90), key=lambda k: -faces[k].m)
    out = []
    while desc or asc:
        if desc:
            out.append(desc.pop(0))
        if asc:
            out.append(asc.pop(0))
    return tuple(out)


def _refine_items(prof: Profile, faces, order, step_deg: float):
    """The profile's facets in order, for estimation.refine: each face (with the length the
    profile gives it: a filler's sliding may have moved its end) and each filler as a free
    vector. Also the facet index of each face of ``order``."""
    from estimation.refine import Filler

    if prof.n_facets == len(order):
        return [faces[f] for f in order], list(range(len(order)))
    pos = _facet_positions(faces, order, prof, step_deg)
    items = []
    for j in range(prof.n_facets):
        if j in pos:
            items.append(replace(faces[order[pos.index(j)]], length=float(prof.lengths[j])))
        else:
            items.append(Filler((float(prof.dx[j]), float(prof.dz[j]))))
    return items, pos


def fillers_in(prof: Profile, faces) -> bool:
    """Does the profile hold facets that are no main face (fillers)?"""
    return prof.n_facets > len(faces)


def _relax_fillers(prof: Profile, faces, order, V, mask, step_deg, ext=None):
    """Slide each vertex between a filler facet and a partial face along that face's line
    (keeping its normal) to where the forward model best matches V: the extension of a face
    into a region the light never reaches is not fixed by the occluders, only by V."""
    pinned = frozenset(k for k, d in enumerate(ext or ()) if d > 1e-12)
    best = None
    starts = [prof, _collapse_fillers(prof, faces, order, step_deg)]
    grooved = _groove_fillers(prof, faces, order, V, mask, step_deg)
    if grooved is not None:
        starts.append(grooved[1])
    for start in starts:
        cand = _slide_fillers(start, faces, order, V, mask, step_deg, pinned)
        r = max_abs_diff(cand[1], V, mask)
        if best is None or r < best[0]:
            best = (r, cand)
    if best[0] > 0:
        grooved = _groove_fillers(best[1][0], faces, order, V, mask, step_deg)
        if grooved is not None and grooved[0] < 0.5 * best[0]:
            best = (grooved[0], grooved[1:])
    return best[1]


def _groove_fillers(prof: Profile, faces, order, V, mask, step_deg):
    """Each filler facet that V still sees (a straight filler between two faces is often lit)
    split into two at a vertex below it: a hidden groove of two facets the light never reaches.
    V does not fix its bottom (the horizon runs over vertices, and a vertex below the filler
    never becomes one, so the rest of V is unchanged): taken from a few points below the filler,
    the best fit kept if it halves the residual. (max residual, profile, V), or None if no
    filler was split."""
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    pos = set(_facet_positions(faces, order, prof, step_deg))
    verts = np.stack([prof.x, prof.z], 1)
    changed = False
    r0 = max_abs_diff(visible_measure(prof, step_deg), V, mask)
    for k in range(prof.n_facets - 1, -1, -1):  # from the right: indices stay valid
        if k in pos:
            continue
        A, B = verts[k], verts[k + 1]
        span = float(np.hypot(*(B - A)))
        trials = []
        for t in (0.25, 0.5, 0.75):
            for depth in (0.5, 1.0, 2.0, 4.0, 8.0, 16.0):
                C = A + t * (B - A) - np.array([0.0, depth * span])
                trial = np.vstack([verts[: k + 1], C, verts[k + 1 :]])
                if not (np.diff(trial[:, 0]) > 0).all():
                    continue  # the filler is too steep to hold a vertex strictly inside it
                trials.append(trial)
        best = None
        if trials:
            T = np.array(trials)
            r = residuals_of(
                np.ascontiguousarray(T[:, :, 0]),
                np.ascontiguousarray(T[:, :, 1]),
                V,
                mask,
                sin_phi,
                cos_phi,
                past,
                float(step_deg),
            )
            work.charge_forward(T.shape[1] - 1, sin_phi.size, T.shape[0])
            i = int(np.argmin(r))  # the first of equal ones, as before
            best = (float(r[i]), trials[i])
        if best is not None and best[0] < 0.5 * r0:
            r0, verts, changed = best[0], best[1], True
            pos = {j + (j > k) for j in pos}
    if not changed:
        return None
    out = Profile(verts[:, 0], verts[:, 1])
    Vm = visible_measure(out, step_deg)
    return max_abs_diff(Vm, V, mask), out, Vm


def _slide_fillers(prof: Profile, faces, order, V, mask, step_deg, pinned=frozenset()):
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    pos = _facet_positions(faces, order, prof, step_deg)
    carried = set(pos)
    verts = np.stack([prof.x, prof.z], 1)
    for k in range(prof.n_facets):
        if k in carried:
            continue
        for neighbour, j in ((k - 1, k), (k + 1, k + 1)):  # (face index, shared vertex)
            if neighbour not in carried or not (0 < j < len(verts) - 1 or len(verts) == 2):
                continue
            f = order[pos.index(neighbour)]
            if not faces[f].partial:
                continue
            if f in pinned:
                continue  # the search fixed this face's extension: its end is no free choice
            a = np.radians(faces[f].alpha_deg)
            e = np.array([np.sin(a), -np.cos(a)])
            lo = verts[j - 1, 0] if j > 0 else -np.inf
            hi = verts[j + 1, 0] if j + 1 < len(verts) else np.inf
            # t moves vertex j along e; keep x strictly between its neighbours. A coarse grid,
            # then a fine one around its best
            span = faces[f].length * 3
            best = (np.inf, 0.0)
            for ts in (np.linspace(-span, span, 121), None):
                if ts is None:
                    step = span / 60
                    ts = best[1] + np.linspace(-step, step, 41)
                r, t = slide_scan(
                    np.ascontiguousarray(verts[:, 0]),
                    np.ascontiguousarray(verts[:, 1]),
                    j,
                    float(e[0]),
                    float(e[1]),
                    ts,
                    float(lo),
                    float(hi),
                    V,
                    mask,
                    sin_phi,
                    cos_phi,
                    past,
                    float(step_deg),
                )
                work.charge_forward(len(verts) - 1, sin_phi.size, len(ts))
                if r < best[0]:
                    best = (r, t)
            verts[j] += best[1] * e
    prof = Profile(verts[:, 0], verts[:, 1])
    return prof, visible_measure(prof, step_deg)


def _collapse_fillers(prof: Profile, faces, order, step_deg) -> Profile:
    """Remove each filler facet between two faces where the faces, extended along their lines,
    meet (a partial face may grow, a fully seen one may not): the simplest hidden groove bottom.
    The caller keeps it only if the forward model then matches V better."""
    verts = np.stack([prof.x, prof.z], 1)
    changed = True
    while changed:
        changed = False
        cur = Profile(verts[:, 0], verts[:, 1])
        pos = _facet_positions(faces, order, cur, step_deg)
        for k in range(1, cur.n_facets - 1):
            if k in pos or k - 1 not in pos or k + 1 not in pos:
                continue
            fa, fb = (faces[order[pos.index(j)]] for j in (k - 1, k + 1))
            A, B = verts[k - 1], verts[k + 2]  # start of the face before, end of the one after
            ea, eb = (
                np.array([np.sin(np.radians(f.alpha_deg)), -np.cos(np.radians(f.alpha_deg))])
                for f in (fa, fb)
            )
            M = np.stack([ea, eb], 1)
            if abs(np.linalg.det(M)) < 1e-12:
                continue
            ta, tb = np.linalg.solve(M, B - A)  # A + ta·ea = B − tb·eb
            grow_a, grow_b = ta - fa.length, tb - fb.length
            tol = 1e-9 * max(fa.length, fb.length)
            if grow_a < -tol or grow_b < -tol:
                continue
            if (grow_a > tol and not fa.partial) or (grow_b > tol and not fb.partial):
                continue
            X = A + ta * ea
            if not (A[0] < X[0] < B[0]):
                continue
            verts, changed = np.vstack([verts[:k], X, verts[k + 2 :]]), True
            break
    return Profile(verts[:, 0], verts[:, 1])


def _facet_positions(faces, order, prof: Profile, step_deg: float) -> list[int]:
    """Index of the profile facet that carries each face of ``order`` (fillers are skipped)."""
    bins = half_vector_bin(prof.alpha_deg, step_deg)
    out, k = [], 0
    for f in order:
        while k < prof.n_facets and bins[k] != faces[f].m:
            k += 1
        out.append(min(k, prof.n_facets - 1))
        k += 1
    return out


def _absolute_occluders(faces, order, prof: Profile, step_deg: float, measured=None) -> np.ndarray:
    """Each occluder in the profile's frame. An occluder was found relative to the end (right)
    or start (left) of the face's *visible* part; a partial face's visible part is ``measured``
    long (d(h)) and sits at one end of the facet, which one the join decided. Of the readings
    (either anchor; for an "either" occluder also the mirror one), the one nearest a vertex."""
    verts = np.stack([prof.x, prof.z], 1)
    pts = []
    for pos, f in zip(_facet_positions(faces, order, prof, step_deg), order, strict=True):
        start, end = verts[pos], verts[pos + 1]
        rights, lefts = [end], [start]
        if measured is not None and measured[f] < faces[f].length:
            a = np.radians(faces[f].alpha_deg)
            seen = measured[f] * np.array([np.sin(a), -np.cos(a)])
            rights.append(start + seen)  # hidden part at the end
            lefts.append(end - seen)  # hidden part at the start
        for o in faces[f].occluders:
            if o.side == "either":
                cands = [r + o.rel for r in rights] + [q + o.rel_alt for q in lefts]
            else:
                cands = [
                    (r if o.side == "right" else q) + o.rel
                    for r, q in zip(rights, lefts, strict=True)
                ]
            dist = [float(np.min(np.hypot(*(verts - c).T))) for c in cands]
            pts.append(cands[int(np.argmin(dist))])
    return np.array(pts).reshape(-1, 2)
