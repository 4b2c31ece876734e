"""The paper's estimator for one cross-section (§3.2–3.5), with a refinement stage beyond it.

Pipeline on a (G, G) grid of V indexed [phi_i, phi_r] (NaN = not measured), each stage a module
of estimation/stages that this one runs in order:

1. main faces: d(h) = max V along each half vector (eq. 11); shadow lengths d_m = d(h) − V on
   usable samples (eq. 12), grazing lines L_n (eqs. 13–14), their concurrency → occluding
   vertices (eqs. 15–16, §3.4.3)                                     — stages.faces
2. join the faces so every occluder lies on the profile (§3.5)        — stages.joins
3. confirm each join with the forward model; count the joins that reproduce V (ambiguity)
                                                                      — stages.confirm
4. fillers (facets the light never reaches) relaxed on V, second chance — stages.fillers
5. beyond the paper: the order annealed on V when no join reproduces it — stages.anneal
6. refinement: least squares on facet lengths and normals, started from the paper's estimate,
   with an uncertainty for every vertex                              — stages.refine

Lengths are in the unit of V. See docs/estimator.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from estimation import budget as work
from estimation.budget import WorkBudget
from estimation.errors import InputError
from estimation.faces import estimate_noise, half_vector_lines
from estimation.grid import checked_grid
from estimation.profile import Profile
from estimation.stages.anneal import anneal_join
from estimation.stages.common import residual
from estimation.stages.confirm import confirm_joins
from estimation.stages.faces import FaceEstimate, absolute_occluders, extract_faces
from estimation.stages.fillers import (
    filler_joins_for_noise,
    fillers_in,
    joins_without_fillers,
    relax_fillers,
    second_chance,
    without_fillers,
)
from estimation.stages.joins import find_joins, join_faces, misses_note, rough_pieces
from estimation.stages.refine import (
    refine_candidates,
    refine_join,
    without_fillers_if_as_good,
)

# the stages' names that other code and the tests import from here
__all__ = [
    "Estimate",
    "EstimateOptions",
    "FaceEstimate",
    "estimate_profile",
    "extract_faces",
    "join_faces",
    "rough_pieces",
]


#: At most this many reproducing joins are kept in :attr:`Estimate.alternatives`.
MAX_ALTERNATIVES = 8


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
    # above this many main faces, skip the join search (at most estimation.join.MAX_FACES)
    max_search_faces: int = 16
    uncertainty: bool = True
    # for the join search, annealing and refinement together: turned into counted work
    # (estimation.budget.WorkBudget), so the result does not depend on the clock
    time_budget_s: float = 30.0
    # the wall-clock outer guard (s; None: the time budget): only when it fires does the clock
    # stop the estimate, and the report says so (the experiment passes a looser one)
    guard_s: float | None = None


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
    # the profiles of the joins that reproduce V as the search confirmed them (at most
    # MAX_ALTERNATIVES, best first): more than one means the BRDF does not decide between them
    # (app/plans/adaptive.py measures where they differ)
    alternatives: list[Profile] = field(default_factory=list)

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
            "timings": work.timings_report(self.timings, self.timings.get("total", 0.0)),
            "work": self.work,
            "notes": self.notes,
        }


def estimate_profile(
    V: np.ndarray, step_deg: float, options: EstimateOptions | None = None
) -> Estimate:
    """Estimate a cross-section from V on the grid of step ``step_deg`` (degrees).

    Deterministic: every stop counts work (estimation.budget) from ``options.time_budget_s``;
    the wall clock stops the estimate only when its outer guard (``options.guard_s``, default
    budget.GUARD_FACTOR × the time budget) fires, and the estimate's ``work`` report and notes
    then say so."""
    opts = options or EstimateOptions()
    budget = WorkBudget(float(opts.time_budget_s), opts.guard_s)
    with work.active(budget):
        est = _estimate(V, step_deg, opts, budget)
    est.work = budget.report()
    if budget.guard_fired:
        est.notes.append(
            f"the wall-clock guard fired after {budget.guard_seconds:g} s (machine "
            "slow or loaded): the estimate stopped early and may differ from run to run"
        )
    return est


def _noise(V: np.ndarray, lines, opts: EstimateOptions, top: float) -> tuple[float, float]:
    """(absolute, relative) noise of one sample: the options', else estimated from V; levels
    below rounding are zero (exact data)."""
    auto = estimate_noise(V, lines)  # of one sample, like the options
    noise = (
        auto[0] if opts.noise_abs is None else opts.noise_abs,
        auto[1] if opts.noise_rel is None else opts.noise_rel,
    )
    if noise[0] < 1e-12 * top:
        noise = (0.0, noise[1])
    if noise[1] < 1e-10:
        noise = (noise[0], 0.0)
    return noise


def _estimate(V: np.ndarray, step_deg: float, opts: EstimateOptions, budget: WorkBudget):
    """The stages in order (estimation.stages); each decides from what the last left."""
    t0 = time.perf_counter()
    g, V, mask, top = checked_grid(V, step_deg)
    notes: list[str] = []
    lines = half_vector_lines(V, step_deg)
    noise = _noise(V, lines, opts, top)
    exact = noise == (0.0, 0.0)
    if opts.max_joins is None:
        opts = replace(opts, max_joins=64 if exact else 512)
    limits = (opts.max_joins, opts.max_nodes)
    timings = {}
    faces = extract_faces(V, step_deg, noise, top, lines)
    measured = [replace(f) for f in faces]  # as extracted; the join and refinement change faces
    budget.split("faces_and_occluders")
    timings["faces_and_occluders"] = time.perf_counter() - t0
    missing = int(g * g - mask.sum())
    if not faces:
        raise InputError("no main face: every half vector is below the noise")

    t1 = time.perf_counter()
    search = find_joins(faces, noise, step_deg, budget, *limits, opts.max_search_faces, notes)
    faces, many, misses = search.faces, search.many, search.misses
    budget.split("join_search")
    timings["join_search"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    conf = confirm_joins(search.result, search.scale, V, mask, step_deg, noise, top)
    candidates, reproducing, tol_max = conf.candidates, conf.reproducing, conf.tol_max
    if not exact and not reproducing and not many and not budget.past(search.stop):
        candidates += filler_joins_for_noise(search, V, mask, step_deg, *limits, budget)
    candidates.sort(key=lambda c: c.rms)
    alternatives = [
        c.profile for c in candidates if (c.max <= tol_max if exact else c.rms <= conf.tol_rms)
    ][:MAX_ALTERNATIVES]
    budget.split("confirm")
    timings["confirm"] = time.perf_counter() - t2
    best = candidates[0]
    refined = False
    vstd = None
    if exact and best.max > tol_max and not many:
        t5 = time.perf_counter()
        best, refined = refine_candidates(
            candidates, faces, best, V, mask, step_deg, noise, tol_max, budget
        )
        budget.split("refine_candidates")
        timings["refine_candidates"] = time.perf_counter() - t5
    if (
        exact
        and best.max > tol_max
        and not many
        and any(c.profile.n_facets > len(faces) for c in candidates)
    ):
        t6 = time.perf_counter()
        hit = second_chance(
            candidates, conf.seen, search, measured, V, mask, step_deg, tol_max, *limits, budget
        )
        if hit is not None:
            best, hit_misses = hit
            # the measured faces again (the refinement above changed them for another join)
            for f, m in zip(faces, measured, strict=True):
                f.length, f.alpha_deg = m.length, m.alpha_deg
            if hit_misses is not None and hit_misses != misses:
                notes[:] = [x for x in notes if x != misses_note(misses)]
                misses = hit_misses
                if misses:
                    notes.append(misses_note(misses))
            reproducing += 1
            refined = False
        budget.split("second_chance")
        timings["second_chance"] = time.perf_counter() - t6
    measured_lengths = [f.length for f in faces]
    joined_faces = [replace(f) for f in faces]  # as the join search left them
    for k, dk in enumerate(best.ext):
        faces[k].length += dk
    if best.max > tol_max and not fillers_in(best.profile, faces) and len(faces) > 2:
        # the occluders did not pin a join that reproduces V: search orders on V itself
        t4 = time.perf_counter()
        # with exact data the occluders leave few orders to anneal over (it rescued 2 of 3000
        # noise-free sections, and spent 2 s on each of 5 it did not): a tenth of the budget
        share = 0.1 if exact and not many else 0.4
        annealed = anneal_join(best, search.vectors, V, mask, step_deg, g, share, budget)
        if annealed is not None:
            best, steps = annealed
            notes.append(f"order searched on V by simulated annealing ({steps} steps)")
        budget.split("anneal")
        timings["anneal"] = time.perf_counter() - t4
    need_refine = opts.refine if opts.refine is not None else (best.max > tol_max or not exact)
    if refined and best.max <= tol_max:
        need_refine = False
    fillers = best.profile.n_facets > len(faces)
    if fillers and best.max > tol_max:
        prof, Vm = relax_fillers(best.profile, faces, best.order, V, mask, step_deg, best.ext)
        rmax, rrms = residual(Vm, V, mask)
        best = replace(best, rms=rrms, max=rmax, profile=prof, V_model=Vm)
    if exact and fillers and best.max > tol_max and not budget.exhausted(0.6):
        # the filler did not close the residual: maybe it stood in for an occluder that a normal
        # known only to its bin put slightly off. Try the joins with one more missed occluder and
        # no filler, each refined, and keep the best if it fits V better
        alt = joins_without_fillers(
            search,
            faces,
            measured_lengths,
            misses + 1,
            V,
            mask,
            step_deg,
            noise,
            *limits,
            budget,
            tol_max,
        )
        if alt is not None and alt[0].max < best.max:
            joined, lengths, alphas = alt
            best = replace(joined, ext=best.ext)
            for k, f in enumerate(best.order):
                faces[f].length = float(lengths[k])
                faces[f].alpha_deg = float(alphas[k])
            fillers = False
            refined = True
            notes.append("a join with one more missed occluder and no filler fits V better")
            if best.max <= tol_max and opts.refine is None:
                need_refine = False  # it reproduces V: refining it only wanders (section 2754)
    if exact and fillers and best.max <= tol_max:
        # the simplest profile that reproduces V: the faces in the same order without the
        # fillers, if that reproduces V too (section 1366 of the experiment: the true profile and
        # three trailing fillers that no light reaches, put there for an occluder that is none)
        plain = without_fillers(best, faces, V, mask, step_deg)
        if plain.max <= tol_max:
            best, fillers = plain, False
            notes.append("the faces alone reproduce V: the fillers the join had are dropped")
    if need_refine and (not fillers or best.max > tol_max):
        t3 = time.perf_counter()
        fit = refine_join(
            best,
            faces,
            V,
            mask,
            step_deg,
            noise,
            uncertainty=opts.uncertainty,
            hold_known=exact and not many,
            budget=budget,
        )
        if fit is not None:
            best, vstd = fit
            refined = True
        budget.split("refine")
        timings["refine"] = time.perf_counter() - t3
    if fillers and not exact and not many and not budget.exhausted(0.9):
        t7 = time.perf_counter()
        plain = without_fillers_if_as_good(
            best, candidates, joined_faces, V, mask, step_deg, noise, opts.uncertainty, budget
        )
        if plain is not None:
            best, plain_faces, vstd = plain
            for f, p in zip(faces, plain_faces, strict=True):
                f.length, f.alpha_deg = p.length, p.alpha_deg
            fillers, refined = False, refined or vstd is not None
            notes.append(
                "the faces alone fit V as well (within Δχ² 9): the fillers the join had are dropped"
            )
        budget.split("plain_join")
        timings["plain_join"] = time.perf_counter() - t7
    if fillers:
        notes.append(
            f"{best.profile.n_facets - len(faces)} filler facet(s) where the light never reaches "
            "(no main face shows them)"
        )
    occ_abs = absolute_occluders(
        faces,
        best.order,
        best.profile,
        step_deg,
        [f.length for f in measured] if len(measured) == len(faces) else None,
    )
    budget.split("total")
    timings["total"] = time.perf_counter() - t0
    if reproducing > 1:
        notes.append(f"{reproducing} joins reproduce V: the BRDF does not decide between them")
    return Estimate(
        profile=best.profile,
        faces=faces,
        order=tuple(best.order),
        occluders_abs=occ_abs,
        joins_found=len(candidates),
        joins_reproducing=int(reproducing),
        search_exhausted=search.result.exhausted,
        occluders_missed=misses,
        residual_max=best.max,
        residual_rms=best.rms,
        V_model=best.V_model,
        noise=noise,
        missing_samples=missing,
        total_samples=g * g,
        refined=refined,
        vertex_std=vstd,
        timings=timings,
        notes=notes,
        faces_measured=measured,
        alternatives=alternatives,
    )
