"""The estimator call that runs in the estimator's process (no Qt imported here)."""

from __future__ import annotations

import numpy as np

from estimation.estimator import Estimate, EstimateOptions, estimate_profile


def estimate_job(V: np.ndarray, step_deg: float, options: EstimateOptions) -> Estimate:
    """:func:`estimation.estimator.estimate_profile`; raises what it raises."""
    return estimate_profile(V, step_deg, options)


def warm_up() -> bool:
    """Import everything (and let numba compile) before the first real request."""
    from estimation.csvio import read_profile  # noqa: F401

    return True
