"""Benchmark: the bundled real stylus profile (config/examples/xy-1.txt) at 1°, 0.5° and 0.25°.

Target (issue: real measurements, "nothing of today is lost"): the estimate's V within 5 % of
the profile's V (relative L2 over the grid, ‖V_est − V‖ / ‖V‖) at 1°, within the default 20 s
budget; the same at the finer steps is reported (the issue asks for those cases to be run).
The profile is a measured surface, not one of our random sections: 131 facets of many slopes.
Each step runs in its own process (its peak RSS is its own); ``det`` = a second estimate in the
process gives the same profile bit for bit.

Run: .venv/bin/python benchmarks/stylus.py [--steps 1 0.5 0.25] [--budget 20]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
import numpy as np
from common.blas import pin_blas
pin_blas()
from estimation.csvio import read_profile
from estimation.forward import visible_measure
from estimation.measured import MeasuredOptions, estimate_measured
step, budget = float(sys.argv[1]), float(sys.argv[2])
p = read_profile(sys.argv[3])
V = visible_measure(p, step)
opts = MeasuredOptions(quantity="visible", time_budget_s=budget)
t0, c0 = time.perf_counter(), time.process_time()
est = estimate_measured(V, step, opts)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
est2 = estimate_measured(V, step, opts)
same = bool(np.array_equal(est.profile.x, est2.profile.x))
same = same and bool(np.array_equal(est.profile.z, est2.profile.z))
Ve = est.model if getattr(est, "model", None) is not None else visible_measure(est.profile, step)
r = est.report()
print(json.dumps({
    "grid": int(V.shape[0]), "facets_true": p.n_facets, "facets": est.profile.n_facets,
    "regime": est.regime, "wall_s": wall, "cpu_s": cpu,
    "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "rel_l2": float(np.linalg.norm(Ve - V) / np.linalg.norm(V)),
    "units": r["budget"]["work_units"], "guard": r["budget"]["wall_clock_guard_fired"],
    "deterministic": same, "flags": len(est.flags),
}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    ap.add_argument("--budget", type=float, default=20.0, help="--time-budget, seconds")
    args = ap.parse_args()
    prof = ROOT / "config" / "examples" / "xy-1.txt"
    print(f"stylus profile {prof.name}, --time-budget {args.budget:g} s")
    print(
        f"{'step':>6} {'grid':>5} {'facets':>7} {'regime':>8} {'wall s':>7} {'cpu s':>6} "
        f"{'RSS MB':>7} {'rel L2':>7} {'units':>11} guard  det"
    )
    for step in args.steps:
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(step), str(args.budget), str(prof)],
            capture_output=True, text=True, cwd=ROOT, timeout=900,
        )  # fmt: skip
        if out.returncode:
            print(f"{step:>6g} error: {out.stderr.strip().splitlines()[-1]}")
            continue
        d = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{step:>6g} {d['grid']:>5} {d['facets']:>7} {d['regime']:>8} {d['wall_s']:>7.1f} "
            f"{d['cpu_s']:>6.1f} {d['rss_mb']:>7.0f} {100 * d['rel_l2']:>6.2f}% "
            f"{d['units']:>11.0f} {'yes' if d['guard'] else 'no':>5} "
            f"{'yes' if d['deterministic'] else 'NO':>4}"
        )


if __name__ == "__main__":
    main()
