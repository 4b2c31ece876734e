"""``microbrdf experiment``: the paper's experiment (§4) — random sections, V, estimate, compare."""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from common.numbers import float_arg, int_arg
from estimation.errors import InputError
from estimation.experiment import GeneratorSettings, section_job
from estimation.grid import check_step

#: the most sections a run takes (each a seed and a result in memory: ~1 kB; 6000 by default)
MAX_SECTIONS = 10_000_000
MAX_SEED = 2**128 - 1  # numpy's SeedSequence takes any integer >= 0; 128 bits is its entropy
MAX_JOBS = 1024
MAX_FACETS = 1000


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiment on random cross-sections",
        description=(
            "Generate random cross-sections (docs/experiments.md), compute V, estimate, and "
            "print how many were recovered exactly, how many only reproduce the BRDF, and how "
            "many are determined by their BRDF at all, by number of facets."
        ),
    )
    p.add_argument(
        "--sections",
        type=int_arg(1, MAX_SECTIONS),
        default=6000,
        help=f"random cross-sections (6000; at most {MAX_SECTIONS:,})",
    )
    p.add_argument("--seed", type=int_arg(0, MAX_SEED), default=0, help="seed (>= 0) (0)")
    p.add_argument("--step-deg", type=float, default=1.0)
    p.add_argument(
        "--noise",
        nargs=2,
        type=float_arg(0.0, 1.0),
        metavar=("REL", "ABS"),
        default=None,
        help="multiplicative noise and a floor as a fraction of max V",
    )
    p.add_argument(
        "--instrument",
        action="store_true",
        help="drop what a two-arm goniometer cannot measure (|phi_i-phi_r|<6°, "
        "phi outside 5°-175°)",
    )
    p.add_argument(
        "--jobs",
        type=int_arg(1, MAX_JOBS),
        default=1,
        help="local processes (without --scheduler) (1)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run the sections on a Dask cluster: a scheduler's address (tcp://host:8786), or "
        "`local` for a local cluster with one worker process per core (app/batch)",
    )
    p.add_argument(
        "--time-budget",
        type=float_arg(0.0, 3600.0, lo_open=True),
        default=5.0,
        help="seconds the estimator may spend on one section (5)",
    )
    p.add_argument("--min-facets", type=int_arg(2, MAX_FACETS), default=3)
    p.add_argument("--max-facets", type=int_arg(2, MAX_FACETS), default=8)
    p.add_argument(
        "--off-grid-normals",
        action="store_true",
        help="normals anywhere inside their half-vector bins, not on the bin centres",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        check_step(args.step_deg)
    except InputError as exc:
        raise InputError(f"--step-deg: {exc}") from None
    if args.scheduler is not None:
        from app.batch.cluster import check_address

        check_address(args.scheduler, "--scheduler")  # before any work
    if args.sections < 1:
        raise InputError("--sections must be at least 1")
    if not 2 <= args.min_facets <= args.max_facets:
        raise InputError("--min-facets/--max-facets: need 2 <= min <= max")
    noise = (0.0, 0.0) if args.noise is None else tuple(args.noise)
    gen = GeneratorSettings(
        n_min=args.min_facets, n_max=args.max_facets, on_grid=not args.off_grid_normals
    )
    seeds = np.random.SeedSequence(args.seed).generate_state(args.sections)
    jobs = [(int(s), args.step_deg, noise, args.instrument, gen, args.time_budget) for s in seeds]
    t0 = time.perf_counter()
    try:
        from rich.progress import track
    except ImportError:  # pragma: no cover

        def track(it, **_):
            return it

    if args.scheduler is not None:
        results, workers = _distributed(jobs, args.scheduler)
        how = f"{workers} Dask worker(s)"
    elif args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(
                track(
                    pool.map(section_job, jobs, chunksize=8),
                    total=len(jobs),
                    description="sections",
                    transient=True,
                )
            )
    else:
        results = [section_job(j) for j in track(jobs, description="sections", transient=True)]
    if args.scheduler is None:
        how = f"{args.jobs} job(s)"
    elapsed = time.perf_counter() - t0
    print_table(results, noise, args)
    print(f"time {elapsed:.1f} s ({1e3 * elapsed / len(results):.1f} ms/section, {how})")
    return 0


def _distributed(jobs: list, scheduler: str) -> tuple[list, int]:
    """The sections on a Dask cluster, with a progress bar; (outcomes, workers)."""
    from rich.progress import Progress

    from app.batch.sections import map_sections

    with Progress(transient=True) as bar:
        task = bar.add_task("sections", total=len(jobs))
        return map_sections(jobs, scheduler, lambda k: bar.advance(task, k))


def print_table(results, noise, args) -> None:
    tol = (
        "vertices to 1e-6 of the width, V to 1e-6 of max V"
        if noise == (0.0, 0.0)
        else ("vertices to 2 % of the width, V to 5 % of max V")
    )
    print(
        f"{len(results)} sections, step {args.step_deg:g}°, noise {noise}, "
        f"instrument gaps {'on' if args.instrument else 'off'} ({tol})"
    )
    head = (
        "facets",
        "sections",
        "recovered",
        "BRDF only",
        "neither",
        "determined",
        "det. recovered",
        "errors",
    )
    print("  ".join(f"{h:>14}" for h in head))
    ns = sorted({r.n_facets for r in results})
    for n in [*ns, None]:
        sel = [r for r in results if n is None or r.n_facets == n]
        rec = sum(r.recovered for r in sel)
        only = sum(r.reproduced and not r.recovered for r in sel)
        neither = sum(not r.reproduced and not r.recovered for r in sel)
        det = [r for r in sel if r.determined]
        cells = (
            "all" if n is None else str(n),
            len(sel),
            _pct(rec, len(sel)),
            _pct(only, len(sel)),
            _pct(neither, len(sel)),
            _pct(len(det), len(sel)),
            _pct(sum(r.recovered for r in det), len(det)),
            sum(bool(r.error) for r in sel),
        )
        print("  ".join(f"{c:>14}" for c in cells))
    allr = results
    print(
        f"BRDF reproduced (recovered or not): "
        f"{_pct(sum(r.reproduced for r in allr), len(allr))}; paper: 80.1 % recovered"
    )
    fired = sum(getattr(r, "guard_fired", False) for r in allr)
    print(
        f"wall-clock guard fired in {fired} section(s)"
        + ("" if not fired else ": those outcomes may depend on the machine's load")
    )


def _pct(k: int, n: int) -> str:
    return f"{k} ({100.0 * k / n:.1f}%)" if n else "0"
