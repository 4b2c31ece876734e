"""The estimator call that runs in the estimator's process (no Qt imported here)."""

from __future__ import annotations

import numpy as np

from estimation.estimator import Estimate, EstimateOptions, estimate_profile
from estimation.incremental import IncrementalEstimator

#: Per plane key and step: the estimator that keeps the last join while the faces stay the same
#: (the worker process lives for the whole session, so the state carries across requests).
_INCREMENTAL: dict[tuple[object, float], IncrementalEstimator] = {}


def estimate_job(
    V: np.ndarray, step_deg: float, options: EstimateOptions, key: object = None
) -> Estimate:
    """The estimate of one plane's grid; with a ``key`` (the plane) incremental across calls
    (:class:`estimation.incremental.IncrementalEstimator`). Raises what the estimator raises."""
    if key is None:
        return estimate_profile(V, step_deg, options)
    inc = _INCREMENTAL.get((key, step_deg))
    if inc is None:
        inc = _INCREMENTAL[(key, step_deg)] = IncrementalEstimator(step_deg, options)
    return inc.update(V)


def warm_up() -> bool:
    """Import everything (and let numba compile) before the first real request."""
    from estimation.csvio import read_profile  # noqa: F401

    return True
