"""Noisy few-facet sections through the 3-D ray caster, estimated as measured data.

Data our flatland forward model did not make: each section of the experiment's generator
(3–8 facets, seeds of ``SeedSequence(--seed)``) sampled at 240 heights (a kink between two
samples is a small facet of its own), six rows of slightly different relief (a little 3-D),
ray-cast in the plane θ = 90° (estimation.experiment ``ray_cast_section``), 1 % multiplicative
noise; then ``estimate_measured`` with the command line's defaults (20 s of counted work).

Printed per section and in all: the facets (true, estimated), the relative L2 of the
estimate's V against the data, the height error (max |z_est(x) − z(x)| over the width, both
from (0, 0), where the estimate's x increases), whether the report says it reproduces the data,
and **how many estimates miss the data (relative L2 > 2 %, twice the noise) without a flag**
— the honesty figure, which should be 0.

    .venv/bin/python benchmarks/raycast.py [--sections 20] [--seed 0] [--budget 20]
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

pin_blas()

from estimation.experiment import random_section, ray_cast_section  # noqa: E402
from estimation.measured import MeasuredOptions, estimate_measured  # noqa: E402


def height_error(est, truth) -> float:
    """max |z_est(x) − z(x)| / width, both profiles from (0, 0) and of unit width; NaN where
    the estimate's x does not increase (an overhang: no height function)."""
    e, t = est.normalised(), truth.normalised()
    ex, ez = e.x - e.x[0], e.z - e.z[0]
    tx, tz = t.x - t.x[0], t.z - t.z[0]
    if np.any(np.diff(ex) < 0):
        return float("nan")
    x = np.linspace(0.0, min(ex[-1], tx[-1]), 2001)
    return float(np.max(np.abs(np.interp(x, ex, ez) - np.interp(x, tx, tz)))) / float(t.width)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sections", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", type=float, default=20.0)
    args = ap.parse_args()
    seeds = np.random.SeedSequence(args.seed).generate_state(args.sections)
    rows = []
    for k, seed in enumerate(seeds):
        rng = np.random.default_rng(int(seed))
        prof = random_section(rng, 1.0)
        V3 = ray_cast_section(prof, rng)
        data = V3 * (1 + 0.01 * rng.standard_normal(V3.shape))
        t = time.process_time()
        est = estimate_measured(data, 1.0, MeasuredOptions(time_budget_s=args.budget))
        cpu = time.process_time() - t
        rep = est.report()
        rel = float(np.sqrt(np.sum((est.model - data) ** 2) / np.sum(data**2)))
        herr = height_error(est.profile, prof)
        ok = bool(rep["reproduces_within_noise"])
        rows.append((rel, herr, ok, cpu))
        print(
            f"section {k:2d} (seed {int(seed)}): {prof.n_facets} facets -> "
            f"{est.profile.n_facets} ({est.regime}); V relative L2 {100 * rel:.2f} %, height "
            f"error {100 * herr:.2f} % of the width; "
            f"{'reproduces' if ok else 'FLAGGED: ' + rep['flags'][0][:110]}; CPU {cpu:.1f} s",
            flush=True,
        )
    rel, herr, ok, cpu = (np.array(col) for col in zip(*rows, strict=True))
    fits = rel <= 0.02
    print()
    print(
        f"{len(rows)} ray-cast sections, 1 % noise: V relative L2 median {100 * np.median(rel):.2f}"
        f" %, worst {100 * rel.max():.2f} %; within 2 %: {int(fits.sum())}"
    )
    print(
        f"height error, % of the width: median {100 * np.nanmedian(herr):.2f}, of the "
        f"{int(fits.sum())} that fit: median {100 * np.nanmedian(herr[fits]):.2f}, worst "
        f"{100 * np.nanmax(herr[fits]):.2f}"
        if fits.any()
        else "no estimate fits within 2 %"
    )
    print(
        f"reported as reproducing the data: {int(ok.sum())}; flagged: {int((~ok).sum())} "
        f"(of them within 2 % anyway: {int((~ok & fits).sum())}); "
        f"**missing the data (> 2 %) without a flag: {int((ok & ~fits).sum())}**"
    )
    print(f"CPU per estimate: median {np.median(cpu):.1f} s, worst {cpu.max():.1f} s")


if __name__ == "__main__":
    main()
