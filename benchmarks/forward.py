"""Benchmark of the forward model (issue: foundation).

Targets: full 1° grid, N = 1,000 facets in <= 10 ms; N = 100,000 in <= 2 s; cost growing no
faster than N log N (measured exponent printed); ratio to the brute-force ray caster at equal
accuracy. Run: .venv/bin/python benchmarks/forward.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from estimation.forward import visible_measure  # noqa: E402
from estimation.grid import grid_angles  # noqa: E402
from estimation.profile import Profile  # noqa: E402
from tests.reference.raycast import brute_force_V  # noqa: E402


def random_profile(n: int, rng) -> Profile:
    x = np.concatenate([[0.0], np.cumsum(rng.uniform(0.1, 1.0, n))])
    return Profile(x, rng.normal(0.0, 0.5, n + 1))


def best_time(fn, repeat: int) -> float:
    fn()  # warm-up (numba compile / cache load)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    sizes = [1_000, 3_000, 10_000, 30_000, 100_000]
    times = []
    print("forward model, full 1° grid (179 x 179), best of several runs")
    for n in sizes:
        p = random_profile(n, rng)
        t = best_time(lambda p=p: visible_measure(p, 1.0), repeat=7 if n < 30_000 else 3)
        times.append(t)
        print(f"  N = {n:>7,d}: {t * 1e3:9.2f} ms")
    slope = np.polyfit(np.log(sizes), np.log(times), 1)[0]
    print(f"  measured exponent d log t / d log N = {slope:.2f} (N log N would be ~1.0-1.1)")
    print(f"  target N=1,000 <= 10 ms: {'PASS' if times[0] <= 0.010 else 'FAIL'}")
    print(f"  target N=100,000 <= 2 s: {'PASS' if times[-1] <= 2.0 else 'FAIL'}")

    # Brute force at equal accuracy: its error bound is 2 L/M per facet in the bin; exact is 1e-12.
    # Compare on a 20-facet profile on a 5° grid at an accuracy of 1e-3 of max V.
    p = random_profile(20, rng)
    step = 5.0
    V = visible_measure(p, step)
    phi = grid_angles(step)
    target = 1e-3 * V.max()
    samples = int(np.ceil(2 * p.lengths.sum() / target))
    pairs = [(i, j) for i in range(0, phi.size, 4) for j in range(phi.size)]
    t0 = time.perf_counter()
    worst = 0.0
    for i, j in pairs:
        ref, _ = brute_force_V(p.x, p.z, phi[i], phi[j], step, samples=samples)
        worst = max(worst, abs(ref - V[i, j]))
    t_brute = (time.perf_counter() - t0) * (phi.size**2 / len(pairs))
    t_exact = best_time(lambda: visible_measure(p, step), repeat=20)
    print(
        f"brute-force ray caster at {samples} samples/facet (error <= {target:.2e}, "
        f"seen {worst:.2e}): {t_brute:.2f} s for the 5° grid of 20 facets; "
        f"exact {t_exact * 1e3:.3f} ms; "
        f"ratio {t_brute / t_exact:,.0f}x"
    )


if __name__ == "__main__":
    main()
