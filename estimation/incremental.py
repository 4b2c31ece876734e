"""Live re-estimation after new samples (beyond the paper): reuse the last join when it still fits.

During an acquisition the grid fills one sample at a time. Re-running the whole estimator each
time repeats the join search, the dominant cost (docs/benchmarks.md). :class:`IncrementalEstimator`
keeps the last estimate; on an update it re-extracts the main faces (one pass over the grid) and,
when they are the same faces as before — same half-vector bins, lengths within the noise, the same
number of occluders on each — keeps the last join and only re-checks it with the forward model. Any
change of the faces, or a residual that grew beyond the noise, falls back to a full estimate.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from estimation.estimator import (
    Estimate,
    EstimateOptions,
    estimate_profile,
    extract_faces,
)
from estimation.faces import estimate_noise, half_vector_lines
from estimation.forward import visible_measure
from estimation.stages.common import sigma_v


class IncrementalEstimator:
    """Estimates for a growing grid of step ``step_deg`` (degrees); see the module docstring."""

    def __init__(self, step_deg: float, options: EstimateOptions | None = None) -> None:
        self.step_deg = float(step_deg)
        self.options = options or EstimateOptions()
        self.last: Estimate | None = None
        self._signature = None
        self.full_runs = 0
        self.reuses = 0

    def _faces_signature(self, V: np.ndarray):
        top = float(np.nanmax(V))
        noise = estimate_noise(V, half_vector_lines(V, self.step_deg))
        noise = (0.0 if noise[0] < 1e-12 * top else noise[0], 0.0 if noise[1] < 1e-10 else noise[1])
        faces = extract_faces(V, self.step_deg, noise, top)
        sig = tuple((f.m, len(f.occluders)) for f in faces)
        lengths = np.array([f.length for f in faces])
        return sig, lengths, noise, top

    def update(self, V: np.ndarray) -> Estimate:
        """The estimate for the grid ``V`` (NaN where not measured yet)."""
        t0 = time.perf_counter()
        V = np.asarray(V, dtype=float)
        sig, lengths, noise, top = self._faces_signature(V)
        prev = self.last
        if prev is not None and self._signature is not None and sig == self._signature[0]:
            old = self._signature[1]
            tol = np.maximum(3.0 * sigma_v(lengths, noise), 1e-9 * top)
            if np.all(np.abs(lengths - old) <= tol):
                mask = np.isfinite(V)
                Vm = visible_measure(prev.profile, self.step_deg)
                r = (Vm - V)[mask]
                rmax = float(np.max(np.abs(r))) if r.size else 0.0
                rrms = float(np.sqrt(np.mean(r**2))) if r.size else 0.0
                allowed = max(prev.residual_max, 1e-6 * top) + 4.0 * float(
                    np.max(sigma_v(top, noise))
                )
                if rmax <= allowed:
                    self.reuses += 1
                    timings = {
                        "reuse_check": time.perf_counter() - t0,
                        "total": time.perf_counter() - t0,
                    }
                    est = replace(
                        prev,
                        V_model=Vm,
                        residual_max=rmax,
                        residual_rms=rrms,
                        missing_samples=int(V.size - mask.sum()),
                        timings=timings,
                        notes=[*prev.notes, "the previous join still fits: reused"],
                    )
                    self.last = est
                    return est
        est = estimate_profile(V, self.step_deg, self.options)
        self.full_runs += 1
        self.last = est
        self._signature = (sig, lengths)
        return est
