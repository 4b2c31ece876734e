"""Benchmarks of the estimator (issue: the paper's estimator).

Targets: the 6000-section experiment (noise-free, 3–8 facets) in <= 60 s on this 2-core machine
with peak memory <= 1 GiB; one 8-facet section in <= 20 ms; incremental re-estimation after one
new sample in <= 50 ms. Run: .venv/bin/python benchmarks/estimator.py [--sections N] [--jobs J]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from estimation.estimator import estimate_profile  # noqa: E402
from estimation.experiment import random_section  # noqa: E402
from estimation.forward import visible_measure  # noqa: E402


def one_section_times(n_facets: int, count: int = 30) -> np.ndarray:
    rng = np.random.default_rng(1)
    times = []
    while len(times) < count:
        p = random_section(rng, 1.0)
        if p.n_facets != n_facets:
            continue
        V = visible_measure(p, 1.0)
        t = time.perf_counter()
        estimate_profile(V, 1.0)
        times.append(time.perf_counter() - t)
    return np.array(times)


def incremental(count: int = 20) -> np.ndarray:
    """Re-estimate after one new sample arrives (the live view's case), with the incremental
    estimator (estimation/incremental.py: the last join is kept while the faces stay the same)."""
    from estimation.incremental import IncrementalEstimator

    rng = np.random.default_rng(2)
    p = random_section(rng, 1.0)
    V = visible_measure(p, 1.0)
    data = np.full_like(V, np.nan)
    order = rng.permutation(V.size)
    data.flat[order[: V.size // 2]] = V.flat[order[: V.size // 2]]
    inc = IncrementalEstimator(1.0)
    inc.update(data)
    times = []
    for k in range(count):
        data.flat[order[V.size // 2 + k]] = V.flat[order[V.size // 2 + k]]
        t = time.perf_counter()
        inc.update(data)
        times.append(time.perf_counter() - t)
    return np.array(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sections", type=int, default=6000)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    estimate_profile(visible_measure(random_section(np.random.default_rng(0), 1.0), 1.0), 1.0)
    t8 = one_section_times(8)
    print(
        f"one 8-facet section: median {1e3 * np.median(t8):.1f} ms, "
        f"p90 {1e3 * np.percentile(t8, 90):.1f} ms (target <= 20 ms)"
    )
    ti = incremental()
    print(
        f"re-estimation after one new sample: median {1e3 * np.median(ti):.1f} ms, "
        f"max {1e3 * np.max(ti):.1f} ms (target <= 50 ms; estimation/incremental.py)"
    )
    if args.sections <= 0:
        return
    cmd = [
        sys.executable,
        "-m",
        "app",
        "experiment",
        "--sections",
        str(args.sections),
        "--seed",
        "0",
        "--jobs",
        str(args.jobs),
    ]
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    wall = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(out.rstrip())
    print(
        f"experiment: {args.sections} sections in {wall:.1f} s with {args.jobs} jobs "
        f"(target 6000 in <= 60 s); peak RSS of one process {peak:.0f} MiB (target <= 1 GiB)"
    )


if __name__ == "__main__":
    main()
