"""The adaptive plan against the 1° raster (issue 16 goals).

Virtual samples from the experiment's generator (estimation/experiment.py ``random_section``,
3–8 facets, seeds from ``SeedSequence(--seed)`` as ``microbrdf experiment`` draws them).

**The denominator is an oracle, not the code under test.** A sample counts as one a two-arm
goniometer's data decide when :func:`estimation.experiment.determined` says so on the
instrument's pairs (``mask=instrument_mask``: |phi_i − phi_r| ≥ 6°, both in 5°–175°): every
facet fully visible at one of them, and no other order of the true facets gives the same exact V
there (every order through the forward model; estimation/_oracle.py). The estimator has no say.
For each of the first ``--samples`` such samples the adaptive plan runs on the **simulated
instrument** (emulated devices, the run service of ``acquire``, 1 % detector noise, fast clock),
and the final estimate (the one ``estimate SESSION.h5`` makes) is compared with the truth; the
1° raster (every reachable pair, 1 % noise, the same final estimator) beside it. The first
``--undecidable`` samples the oracle calls undetermined on those pairs (the "cannot decide"
class) run too: the plan should report them undecided, and how often it does is counted.

Printed per sample and as median / worst: the vertex error (fraction of the width), the points
measured and their fraction of the raster's reachable points, why it stopped, and the time a
complete run would take in ``real`` mode with ``config/hardware-example.toml``'s motion model
(the measured route's moves + per point settle, integration and overhead, + the planner's
estimates as timed here).

    .venv/bin/python benchmarks/adaptive.py [--samples 20] [--undecidable 10] [--seed 0]
        [--virtual] [--keep DIR] [--rough K]

``--rough K`` runs only K rough sections (80 facets, rms slope 20°: the rough stop rule) and
prints d(h) and V along the bins from what was measured against the truth, the raster's beside.
``--keep DIR`` keeps the sessions (``DIR/s<k>.h5``, k the draw's index) for a look afterwards.
``--virtual`` measures with the forward model and the same noise instead of the instrument
(faster; the same planner).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from app.config import load_config  # noqa: E402
from app.plans.adaptive import AdaptivePlanner, run_virtual  # noqa: E402
from app.plans.check import Limits, route_time  # noqa: E402
from app.plans.model import adaptive_plan  # noqa: E402
from estimation.estimator import EstimateOptions, estimate_profile  # noqa: E402
from estimation.experiment import (  # noqa: E402
    bin_fidelity,
    closest_other_order_chi2,
    determined,
    instrument_mask,
    random_section,
    rough_section,
)
from estimation.forward import visible_measure  # noqa: E402

STEP = 1.0
#: seeds whose first simulated run a device fault stopped (run again once)
FAULTS: list[int] = []


def vertex_error(est, truth) -> float:
    """Max vertex distance / the truth's width after both start at (0, 0); inf for another
    vertex count. (Before issue 16b this was the distance in length units: the sections are
    2–9 units wide, so the old figures overstated the error by that factor.)"""
    if est is None:
        return float("inf")
    e, t = est.normalised(), truth.normalised()
    b = np.stack([e.x - e.x[0], e.z - e.z[0]], 1)
    a = np.stack([t.x - t.x[0], t.z - t.z[0]], 1)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max()) / float(truth.width)


def raster_error(prof, rng) -> tuple[float, int]:
    """The 1° raster's vertex error (the final estimator, 20 s of counted work) and its
    reachable points."""
    V = visible_measure(prof, STEP)
    data = V * (1 + 0.01 * rng.standard_normal(V.shape))
    phi = np.arange(1, V.shape[0] + 1) * STEP
    reach = instrument_mask(STEP) & (phi[:, None] < phi[None, :])
    data[~reach] = np.nan
    try:
        est = estimate_profile(data, STEP, EstimateOptions(time_budget_s=20.0, guard_s=120.0))
    except Exception:
        return float("inf"), int(reach.sum())
    return vertex_error(est.profile, prof), int(reach.sum())


class DeviceFault(RuntimeError):
    """A simulated run a device fault stopped (lamp off, motion halted)."""


def run_instrument(prof, seed: int, tmp: Path, k: int):
    """One adaptive run on the simulated instrument; (final profile, planner, route, seconds)."""
    from app.run.estimate_job import estimate_plane
    from app.run.service import RunRequest, prepare_run
    from app.run.sim_backend import SimulatedInstrument
    from app.session import read_session
    from app.session_estimate import session_grids
    from calibration.records import CalibrationStore

    store = CalibrationStore(tmp / "cal")
    path = tmp / f"s{k}.h5"
    t0 = time.perf_counter()
    with SimulatedInstrument(prof, noise_rel=0.01, seed=seed, acceptance_deg=STEP) as inst:
        run = prepare_run(
            inst,
            RunRequest(adaptive_plan(STEP), path, estimate_every=0),
            store=store,
            say=lambda _m: None,
        )
        run.start()
        state = run.wait()
        run.close()
        planner = run.engine.planner
    if state == "failed":  # a device fault stopped it safely (the emulators under load)
        raise DeviceFault(path)
    dt = time.perf_counter() - t0
    s = read_session(path)
    step, grids = session_grids(s)
    est = estimate_plane(grids[90.0], step)
    route = [planner.points[int(i)] for i in s.points["plan_index"]]
    return est.profile, planner, route, dt


def run_virtual_sample(prof, rng):
    V = visible_measure(prof, STEP)
    noise = rng.standard_normal(V.shape)
    planner = AdaptivePlanner(adaptive_plan(STEP), Limits())

    def measure(p):
        i, j = int(round(p.phi_i_deg / STEP)) - 1, int(round(p.phi_r_deg / STEP)) - 1
        return float(V[i, j] * (1 + 0.01 * noise[i, j]))

    t0 = time.perf_counter()
    route = run_virtual(planner, measure)
    from app.run.estimate_job import estimate_plane

    est = estimate_plane(planner.grid(90.0), STEP)
    return est.profile, planner, route, time.perf_counter() - t0


def _run(args, prof, seed: int, tmp: Path, k: int, motion):
    """One adaptive run: (error, points, real-mode s, wall s, planner)."""
    t_est0 = time.process_time()
    if args.virtual:
        est, planner, route, wall = run_virtual_sample(prof, np.random.default_rng(seed + 2))
    else:
        try:
            est, planner, route, wall = run_instrument(prof, seed + 2, tmp, k)
        except DeviceFault:  # counted and run again, once, from the start
            FAULTS.append(seed)
            print(f"seed {seed}: a device fault stopped the run; running it again", flush=True)
            est, planner, route, wall = run_instrument(prof, seed + 2, tmp, k + 10_000)
    cpu = time.process_time() - t_est0
    move_s, _ = route_time(route, motion)
    real_s = move_s + len(route) * motion.per_point_s + cpu
    return vertex_error(est, prof), len(route), real_s, wall, planner


def rough(args) -> None:
    """The rough goal: ``--rough K`` rough sections (``rough_section`` of seeds 0..K−1: 80
    facets, rms slope 20°, a continuum of normals), each run adaptively; d(h) and V along every
    bin holding signal (:func:`estimation.experiment.bin_fidelity`, fractions of the bin's d)
    from what was measured, against the truth, beside the 1° raster's (every reachable pair
    with the same 1 % noise)."""
    hw = load_config(ROOT / "config" / "hardware-example.toml")
    motion = hw.motion()
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = args.keep or Path(tmpd)
        tmp.mkdir(parents=True, exist_ok=True)
        os.environ["MICROBRDF_DATA_DIR"] = str(tmp)
        for k in range(args.rough):
            prof = rough_section(np.random.default_rng(k))
            V = visible_measure(prof, STEP)
            _, n, real_s, wall, planner = _run(args, prof, k, tmp, k, motion)
            plane = planner.status[90.0]
            bins = planner.bin_cells(90.0)
            d_err, v_err = bin_fidelity(planner.grid(90.0), V, bins, STEP)
            R = V * (1 + 0.01 * np.random.default_rng(k + 1).standard_normal(V.shape))
            raster = np.full(V.shape, np.nan)
            for ij in bins.values():
                raster[ij[:, 0], ij[:, 1]] = R[ij[:, 0], ij[:, 1]]
            rd, rv = bin_fidelity(raster, V, bins, STEP)
            reach = planner.reachable_count
            rows.append((n / reach, real_s, d_err, v_err, rd, rv))
            print(
                f"rough {k}: {n} points ({100 * n / reach:.1f} % of {reach}), real-mode "
                f"{real_s / 60:.1f} min, here {wall:.0f} s; {len(d_err)} bins with signal: d(h) "
                f"error median {100 * np.median(d_err):.2f} % / worst {100 * d_err.max():.2f} % "
                f"(raster {100 * np.median(rd):.2f} / {100 * rd.max():.2f}), V along the bins "
                f"median {100 * np.median(v_err):.2f} % / worst {100 * v_err.max():.2f} % "
                f"(raster {100 * np.median(rv):.2f} / {100 * rv.max():.2f}); {plane.done_reason}",
                flush=True,
            )
    frac = np.array([r[0] for r in rows])
    real = np.array([r[1] for r in rows])
    cat = [np.concatenate([r[i] for r in rows]) for i in (2, 3, 4, 5)]
    print()
    print(
        f"{len(rows)} rough sections, 1 % noise (one sample's sigma = 1 % of its V): points "
        f"{100 * np.median(frac):.2f} % median / {100 * frac.max():.2f} % worst of the raster's; "
        f"real mode median {np.median(real) / 60:.1f} min, worst {real.max() / 60:.1f} min"
    )
    for name, a, b in (("d(h)", cat[0], cat[2]), ("V along the bins", cat[1], cat[3])):
        print(
            f"{name}, % of each bin's d: adaptive median {100 * np.median(a):.2f}, worst "
            f"{100 * a.max():.2f}; raster median {100 * np.median(b):.2f}, worst "
            f"{100 * b.max():.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--undecidable", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--virtual", action="store_true")
    ap.add_argument("--max-tries", type=int, default=200)
    ap.add_argument("--keep", type=Path, help="keep the sessions (s<k>.h5) in this folder")
    ap.add_argument(
        "--rough", type=int, default=0, help="only this many rough sections (the rough stop rule)"
    )
    args = ap.parse_args()
    if args.rough:
        rough(args)
        return
    hw = load_config(ROOT / "config" / "hardware-example.toml")
    motion = hw.motion()
    mask = instrument_mask(STEP)
    seeds = np.random.SeedSequence(args.seed).generate_state(args.max_tries)
    rows = []
    und = []
    drawn = {True: 0, False: 0}
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        if args.keep:
            tmp = args.keep
            tmp.mkdir(parents=True, exist_ok=True)
        os.environ["MICROBRDF_DATA_DIR"] = str(tmp)
        for k, seed in enumerate(seeds):
            if len(rows) >= args.samples and len(und) >= args.undecidable:
                break
            rng = np.random.default_rng(int(seed))
            prof = random_section(rng, STEP)
            Vt = visible_measure(prof, STEP)
            decided = determined(prof, Vt, STEP, mask=mask)
            drawn[decided] += 1
            # the same oracle with a tolerance of 2 % of max V (two samples' noise at the top):
            # determined there means no other order hides under the noise at every pair
            at_noise = decided and determined(prof, Vt, STEP, tol=0.02, mask=mask)
            # the noise's own oracle: every other order apart by χ² ≥ 9 at 1 % noise (a 1e-4
            # floor of max V) over the reachable pairs: the data decide it at the noise
            chi2 = closest_other_order_chi2(prof, STEP, 0.01, 1e-4, mask) if decided else 0.0
            if decided and len(rows) < args.samples:
                r_err, reachable = raster_error(prof, np.random.default_rng(int(seed) + 1))
                err, n, real_s, wall, planner = _run(args, prof, int(seed), tmp, k, motion)
                plane = planner.status[90.0]
                rows.append((prof.n_facets, err, r_err, n, reachable, real_s, wall,
                             planner.stop_reason, plane.done_reason, plane.undecided,
                             at_noise, plane.unconfirmed, chi2 >= 9.0))  # fmt: skip
                tag = "" if at_noise else ", near-ambiguous"
                tag += "" if chi2 >= 9.0 else f", chi2 {chi2:.1f} < 9"
                print(
                    f"sample {len(rows):2d} (seed {int(seed)}{tag}): {prof.n_facets} facets, error "
                    f"{100 * err:.3f} % (raster {100 * r_err:.3f} %), {n} points "
                    f"({100 * n / reachable:.1f} % of {reachable}), real-mode "
                    f"{real_s / 60:.1f} min, here {wall:.0f} s; {plane.done_reason}",
                    flush=True,
                )
            elif not decided and len(und) < args.undecidable:
                err, n, real_s, wall, planner = _run(args, prof, int(seed), tmp, k, motion)
                plane = planner.status[90.0]
                und.append((prof.n_facets, err, n, plane.undecided, plane.done_reason))
                print(
                    f"undetermined {len(und):2d} (seed {int(seed)}): {prof.n_facets} facets, "
                    f"error {100 * err:.3f} %, {n} points; reported "
                    f"{'UNDECIDED' if plane.undecided else 'decided'}: {plane.done_reason}",
                    flush=True,
                )
    if not rows:
        print("no sample")
        return
    err = np.array([r[1] for r in rows])
    r_err = np.array([r[2] for r in rows])
    frac = np.array([r[3] / r[4] for r in rows])
    real = np.array([r[5] for r in rows])
    wall = np.array([r[6] for r in rows])
    within = int((err <= 0.02).sum())
    print()
    print(
        f"oracle (determined on the instrument's pairs): {drawn[True]} of "
        f"{drawn[True] + drawn[False]} drawn samples determined; instrument: "
        f"{'forward model + 1 % noise' if args.virtual else 'simulated'}"
    )
    print(
        f"{len(rows)} determined samples: vertex error, % of the width: median "
        f"{100 * np.median(err):.3f}, worst {100 * err.max():.3f}; within 2 %: "
        f"{within}/{len(rows)} (raster: median {100 * np.median(r_err):.3f}, worst "
        f"{100 * r_err.max():.3f}, within 2 %: {int((r_err <= 0.02).sum())}/{len(rows)})"
    )
    print(
        f"points, % of the raster's: median {100 * np.median(frac):.2f}, worst "
        f"{100 * frac.max():.2f}"
    )
    print(
        f"real mode (hardware-example.toml motion): median {np.median(real) / 60:.1f} min, worst "
        f"{real.max() / 60:.1f} min; here (wall): median {np.median(wall):.0f} s, worst "
        f"{wall.max():.0f} s"
    )
    for label, col in (
        ("determined also at the noise (oracle tol 2 % of max V)", 10),
        ("decided at the noise (every other order chi2 >= 9 at 1 % noise)", 12),
    ):
        sub = [r for r in rows if r[col]]
        if not sub:
            continue
        ce = np.array([r[1] for r in sub])
        rest = [r for r in rows if not r[col]]
        print(
            f"of them {label}: {len(sub)}; error median {100 * np.median(ce):.3f} %, worst "
            f"{100 * ce.max():.3f} %, within 2 %: {int((ce <= 0.02).sum())}/{len(sub)}; the "
            f"others reported undecided: {sum(r[9] for r in rest)}/{len(rest)}"
        )
    near = [r for r in rows if not r[10]]
    if near:
        print(
            f"near-ambiguous (another order within 2 % of max V at every pair): {len(near)}; "
            f"reported undecided: {sum(r[9] for r in near)}, decided and > 2 % off: "
            f"{sum((not r[9]) and r[1] > 0.02 for r in near)}"
        )
    unconf = [r for r in rows if r[11]]
    print(
        f"determined samples reported unconfirmed (no join reproduced V): {len(unconf)}/"
        f"{len(rows)} (of which within 2 %: {sum(r[1] <= 0.02 for r in unconf)})"
    )
    flagged = [r for r in rows if r[9]]
    print(
        f"determined samples reported undecided: {len(flagged)}/{len(rows)} (of which within "
        f"2 % anyway: {sum(r[1] <= 0.02 for r in flagged)})"
    )
    if not args.virtual:
        print(f"runs a device fault stopped (run again from the start): {len(FAULTS)}")
    if und:
        hit = sum(u[3] for u in und)
        wrong = sum((not u[3]) and u[1] > 0.02 for u in und)
        print(
            f"undetermined samples reported undecided: {hit}/{len(und)}; reported decided and "
            f"> 2 % off (a confident wrong answer): {wrong}/{len(und)}"
        )


if __name__ == "__main__":
    main()
