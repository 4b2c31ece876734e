"""Benchmark: slices measured through the instrument's angular response (issue 25).

A narrow lobe (Beckmann α = 0.012 and 0.03, GGX α = 0.02; metal 1.2+7.3j, 0.5° steps, 7
incidences 10°–70°, 1 % noise) seen through a detector aperture of 2° (full width) and a source
divergence of 0.3° (σ), estimated with the response given (`--aperture-deg 2 --divergence-deg
0.3`) and without. Figures: the fitted scale (truth 1: the slices are calibrated), the rms slope
per direction against the truth where it is finite (Beckmann: α/√2), the lobe's worst
incidence, the albedo (truth 0), CPU seconds. Default time budget (20 s of counted work).

Run: .venv/bin/python benchmarks/response.py
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimation.fresnel import parse_index  # noqa: E402
from estimation.measured import MeasuredOptions, estimate_measured  # noqa: E402
from estimation.microfacet import lab_slice, slice_grid  # noqa: E402
from estimation.response import Response, apply_response, response_weights  # noqa: E402

CASES = [
    ("Beckmann 0.012", [("beckmann", 0.012, 1.0)], 0.012 / math.sqrt(2)),
    ("Beckmann 0.03", [("beckmann", 0.03, 1.0)], 0.03 / math.sqrt(2)),
    ("GGX 0.02", [("ggx", 0.02, 1.0)], math.inf),
]


def main() -> None:
    step, n = 0.5, parse_index("1.2+7.3j")
    inc = np.round(np.linspace(10.0, 70.0, 7) / step) * step
    resp = Response(2.0, 0.3)
    print(f"{'case':16} {'response':9} {'scale':>6} {'rms slope (truth)':>20} "
          f"{'lobe worst':>10} {'albedo':>7} {'CPU s':>6}")  # fmt: skip
    for name, comps, truth in CASES:
        ti, to, f = lab_slice("mixture", comps, step, inc, n=n)
        g0 = slice_grid(ti, to, f, step)
        measured = np.isfinite(g0)
        seen = apply_response(np.where(measured, g0, 0.0), response_weights(resp, step))
        noisy = seen * (1 + 0.01 * np.random.default_rng(7).standard_normal(seen.shape))
        y = np.where(measured, noisy, np.nan)
        for label, r in (("given", resp), ("none", None)):
            t = time.process_time()
            est = estimate_measured(y, step, MeasuredOptions(quantity="brdf3d", ior=n, response=r))
            rep = est.report()
            rms = rep.get("rough", {}).get("rms_slope", math.nan)
            cpu = time.process_time() - t
            print(f"{name:16} {label:9} {est.scale:6.3f} {rms:9.5f} ({truth:8.5f}) "
                  f"{rep['regions']['lobe']['relative_l2_worst']:10.2%} "
                  f"{est.diffuse_albedo:7.4f} {cpu:6.1f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
