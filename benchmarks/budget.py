"""Benchmark of the estimator's work budget (estimation.budget; issue 13, "deterministic and
bounded").

1. Calibration: the work units charged for each kind of work against its measured CPU time
   (one unit is meant to be about one microsecond of the reference machine): the forward model
   (``forward_cost``), a node of the join search (``NODE_UNITS``), a least-squares evaluation of
   the refinement, an annealing step.
2. ``--time-budget`` holds: a hard case (the stylus profile config/examples/xy-1.txt forward-
   modelled at 0.5°, the rough path: annealing and refinement over 131 facets) estimated with
   budgets of 2, 5 and 20 s; wall time against the budget (goal: within 10 %), the work used,
   and whether the wall-clock guard fired.

Run: .venv/bin/python benchmarks/budget.py [--budgets 2 5 20] [--skip-calibration]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.blas import pin_blas  # noqa: E402

pin_blas()  # as the command line does

from estimation import budget as work  # noqa: E402
from estimation.csvio import read_profile  # noqa: E402
from estimation.estimator import EstimateOptions, estimate_profile  # noqa: E402
from estimation.experiment import random_section  # noqa: E402
from estimation.forward import visible_measure  # noqa: E402
from estimation.profile import Profile  # noqa: E402


def _random_profile(n: int, seed: int) -> Profile:
    rng = np.random.default_rng(seed)
    a = np.radians(rng.uniform(20.0, 160.0, n))
    L = rng.uniform(0.5, 1.5, n)
    w = np.stack([L * np.sin(a), -L * np.cos(a)], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    return Profile(v[:, 0], v[:, 1])


def _cpu(fn, min_s: float = 0.3) -> tuple[float, int]:
    """CPU seconds per call of ``fn`` (repeated for at least ``min_s``), and the calls."""
    fn()
    k, t0 = 0, time.process_time()
    while True:
        fn()
        k += 1
        dt = time.process_time() - t0
        if dt >= min_s:
            return dt / k, k


def calibrate() -> None:
    print("calibration: units charged vs measured CPU time (1 unit = 1 µs is the aim)")
    print(f"{'work':<34} {'units':>10} {'CPU µs':>10} {'µs/unit':>8}")
    for n, step in ((4, 1.0), (8, 1.0), (30, 1.0), (131, 1.0), (8, 0.5), (131, 0.5), (500, 0.5)):
        p = _random_profile(n, n)
        g = int(round(180 / step)) - 1
        t, _ = _cpu(lambda p=p, step=step: visible_measure(p, step))
        u = work.forward_cost(n, g)
        print(
            f"{f'forward model N={n} step={step:g}°':<34} {u:>10.0f} {1e6 * t:>10.0f} "
            f"{1e6 * t / u:>8.2f}"
        )
    # the whole estimator on experiment sections: units used against CPU time, all stages
    rng = np.random.default_rng(0)
    units = cpu = 0.0
    for _ in range(60):
        p = random_section(rng, 1.0)
        V = visible_measure(p, 1.0)
        t0 = time.process_time()
        est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=100.0))
        cpu += time.process_time() - t0
        units += est.work["work_units"]
    print(
        f"{'estimator, 60 experiment sections':<34} {units:>10.0f} {1e6 * cpu:>10.0f} "
        f"{1e6 * cpu / units:>8.2f}"
    )
    # a hard section's stages (the experiment's section 179 of seed 0)
    s = np.random.SeedSequence(0).generate_state(180)[179]
    p = random_section(np.random.default_rng(int(s)), 1.0)
    V = visible_measure(p, 1.0)
    t0 = time.process_time()
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=100.0))
    dt = time.process_time() - t0
    print(
        f"{'estimator, hard section (179)':<34} {est.work['work_units']:>10.0f} "
        f"{1e6 * dt:>10.0f} {1e6 * dt / est.work['work_units']:>8.2f}"
    )


def stylus_v(step: float) -> np.ndarray:
    p = read_profile(ROOT / "config" / "examples" / "xy-1.txt")
    return visible_measure(p, step)


def budgets(values: list[float], step: float) -> None:
    V = stylus_v(step)
    print(
        f"\n--time-budget: xy-1 stylus profile forward-modelled at {step:g}° "
        f"({V.shape[0]}×{V.shape[1]} grid)"
    )
    print(
        f"{'budget s':>9} {'wall s':>8} {'wall/budget':>12} {'CPU s':>7} {'units':>11} "
        f"{'limit':>11} {'guard':>6} {'residual/max V':>15}"
    )
    for b in values:
        t0, c0 = time.perf_counter(), time.process_time()
        est = estimate_profile(V, step, EstimateOptions(time_budget_s=b))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        w = est.work
        print(
            f"{b:>9g} {wall:>8.2f} {wall / b:>12.2f} {cpu:>7.2f} {w['work_units']:>11.0f} "
            f"{w['work_limit']:>11.0f} {str(w['wall_clock_guard_fired']):>6} "
            f"{est.residual_max / V.max():>15.4f}"
        )


def repeat(b: float, step: float) -> None:
    """The same input twice: bit-identical unless the guard fired."""
    V = stylus_v(step)
    a, c = (estimate_profile(V, step, EstimateOptions(time_budget_s=b)) for _ in range(2))
    same = bool(
        np.array_equal(a.profile.x, c.profile.x) and np.array_equal(a.profile.z, c.profile.z)
    )
    fired = a.guard_fired or c.guard_fired
    print(f"\nxy-1 at {step:g}°, {b:g} s twice: identical profiles {same} (guard fired: {fired})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budgets", type=float, nargs="+", default=[2.0, 5.0, 20.0])
    ap.add_argument("--step", type=float, default=0.5)
    ap.add_argument("--skip-calibration", action="store_true")
    args = ap.parse_args()
    if not args.skip_calibration:
        calibrate()
    budgets(args.budgets, args.step)
    repeat(args.budgets[0], args.step)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
