"""The one estimator call of a plane's V grid, for live, offline and replay (no Qt here: it also
runs in the GUI's estimator process).

- :func:`estimate_plane` — the full estimate (:func:`estimation.estimator.estimate_profile`):
  ``estimate SESSION.h5`` and every live estimator's final estimate at the end of a run or a
  replay, so those three are the same for the same points;
- :func:`estimate_job` — with a ``key`` (the plane) incremental across calls
  (:class:`estimation.incremental.IncrementalEstimator`: the last join is kept while the main
  faces stay the same), the cheap estimates during a run; ``final=True`` is
  :func:`estimate_plane`.
"""

from __future__ import annotations

import numpy as np

from estimation.estimator import Estimate, EstimateOptions, estimate_profile
from estimation.incremental import IncrementalEstimator

#: The options of the final (and offline default) estimate.
FINAL_OPTIONS = EstimateOptions(time_budget_s=20.0)

#: Per plane key and step: the estimator that keeps the last join while the faces stay the same
#: (in the GUI's worker process it lives for the whole session, so the state carries across).
_INCREMENTAL: dict[tuple[object, float], IncrementalEstimator] = {}
MAX_INCREMENTAL = 64


def estimate_plane(
    V: np.ndarray, step_deg: float, options: EstimateOptions | None = None
) -> Estimate:
    """The full estimate of one plane's V grid (NaN where not measured)."""
    return estimate_profile(np.asarray(V, dtype=float), float(step_deg), options or FINAL_OPTIONS)


def estimate_job(
    V: np.ndarray,
    step_deg: float,
    options: EstimateOptions,
    key: object = None,
    final: bool = False,
) -> Estimate:
    """One estimate (see the module docstring). Raises what the estimator raises."""
    if final or key is None:
        return estimate_plane(V, step_deg, FINAL_OPTIONS if final else options)
    inc = _INCREMENTAL.get((key, step_deg))
    if inc is None:
        while len(_INCREMENTAL) >= MAX_INCREMENTAL:  # bounded: the oldest plane goes
            _INCREMENTAL.pop(next(iter(_INCREMENTAL)))
        inc = _INCREMENTAL[(key, step_deg)] = IncrementalEstimator(step_deg, options)
    return inc.update(V)
