"""Compile and cache the estimator's numba kernels ahead of first use.

The first estimate in a fresh install compiles the join search, the forward model's kernels,
the run segmentation and the experiment's determinedness oracle (~30 s on the 2-core machine);
afterwards they load from numba's cache in ~0.5 s. ``make setup`` runs this once, so the first
``microbrdf estimate``, live estimate or experiment does not pay it.
Run: ``python -m estimation.warmup``.
"""

from __future__ import annotations

import time

import numpy as np


def main() -> None:
    from estimation.estimator import EstimateOptions, estimate_profile
    from estimation.experiment import determined, random_section
    from estimation.forward import visible_measure

    t = time.perf_counter()
    rng = np.random.default_rng(0)
    for _ in range(12):  # enough sections that every kernel runs (occluders, fillers, refinement)
        p = random_section(rng, 1.0)
        V = visible_measure(p, 1.0)
        estimate_profile(V, 1.0, EstimateOptions(time_budget_s=2.0))
        determined(p, V, 1.0)  # the experiment's oracle (estimation._oracle)
    # every order-fixed linear-algebra kernel (estimation.linalg), whichever path uses it
    from estimation import linalg

    A = rng.standard_normal((12, 4))
    S = linalg.gram(A)
    linalg.lstsq(A, A[:, 0])
    linalg.nnls(np.abs(A), np.abs(A[:, 1]))
    linalg.singular(A)
    linalg.inv_spd(S)
    linalg.pinv_sym(S)
    linalg.matmul(A, S)
    linalg.norm(A)
    print(f"estimator kernels compiled and cached in {time.perf_counter() - t:.1f} s")


if __name__ == "__main__":
    main()
