"""Benchmarks of estimates from measured-like slices (issue: real measurements).

Targets: a lab-style slice (≤ 65k grid cells, ~2k samples: 5–15 incidence angles, outgoing every
0.5–0.7°, a Lambertian floor, noise) estimated in ≤ 30 s and ≤ 1 GiB, deterministically;
`forward(estimate(x))` within 10 % of x (relative L2 per incidence on the lobe, one global scale);
the rms slope of a 3-D Gaussian height field within 10 %.

The data are analytic microfacet BRDFs (estimation.microfacet: Beckmann, GGX, Smith shadowing,
Fresnel for a metal or a dielectric) and 3-D height fields through the 3-D ray caster — not our
flatland forward model. Each case runs in its own process (its peak RSS is its own).

Run: .venv/bin/python benchmarks/measured.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
METAL, GLASS = "1.2+7.3j", "1.5"

#: (model, alpha, step, incidences, ior, floor relative to the peak)
LAB_CASES = [
    ("beckmann", 0.05, 0.5, 5, METAL, 1e-6),
    ("beckmann", 0.1, 0.703125, 7, METAL, 1e-4),
    ("beckmann", 0.2, 0.703125, 7, METAL, 1e-3),
    ("beckmann", 0.3, 0.5, 10, GLASS, 1e-2),
    ("beckmann", 0.5, 0.703125, 7, METAL, 1e-3),
    ("ggx", 0.05, 0.703125, 7, METAL, 1e-2),
    ("ggx", 0.1, 0.5, 15, GLASS, 1e-4),
    ("ggx", 0.2, 0.5, 10, METAL, 1e-3),
    ("ggx", 0.3, 0.703125, 7, METAL, 1e-6),
    ("ggx", 0.5, 0.703125, 15, METAL, 1e-3),
]
#: (name, correlation x, correlation y, second scale, rms slope in x)
FIELD_CASES = [
    ("gaussian", 4.0, 4.0, None, 0.2),
    ("anisotropic", 3.0, 8.0, None, 0.2),
    ("two-scales", 6.0, 6.0, 0.5, 0.2),
    ("gaussian-steep", 5.0, 5.0, None, 0.35),
]

CHILD = r"""
import json, resource, sys, time
import numpy as np
from common.blas import pin_blas
pin_blas()  # as the command line does
from estimation.measured import MeasuredOptions, estimate_measured
from estimation.quantities import rms_slope
from estimation.fresnel import parse_index
kind = sys.argv[1]
if kind == "lab":
    from estimation.microfacet import lab_slice
    from estimation.csvio import read_brdf
    model, alpha, step, ninc, ior, floor = sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]), sys.argv[6], float(sys.argv[7])
    inc = np.round(np.linspace(11.25, 78.75, ninc) / step) * step
    n = parse_index(ior)
    ti, to, f = lab_slice(model, alpha, step, inc, n=n, diffuse_rel=floor, noise_rel=0.01, noise_abs_rel=1e-4, seed=1)
    path = sys.argv[8]
    with open(path, "w") as fh:
        fh.write("theta_i_deg,theta_o_deg,value\n")
        fh.writelines(f"{a:.10g},{b:.10g},{v:.12g}\n" for a, b, v in zip(ti, to, f))
    t = read_brdf(path)
    y, step = t.to_grid(), t.step_deg
    truth = alpha / np.sqrt(2) if model == "beckmann" else None
    rho_true = floor * float(np.max(f)) * np.pi
else:
    from scipy.ndimage import gaussian_filter
    from estimation.forward3d import HeightField, brdf3d
    cx, cy, sec, rms = float(sys.argv[2]), float(sys.argv[3]), sys.argv[4].lower(), float(sys.argv[5])
    rng = np.random.default_rng(7)
    z = gaussian_filter(rng.standard_normal((128, 128)), (cy, cx), mode="wrap")
    z = z / np.std(np.diff(z, axis=1))
    if sec != "none":
        z2 = gaussian_filter(rng.standard_normal((128, 128)), 1.5, mode="wrap")
        z = z + float(sec) * z2 / np.std(np.diff(z2, axis=1))
    z = z * rms / np.std(np.diff(z, axis=1))
    truth = float(np.sqrt(np.mean(np.diff(z, axis=1) ** 2)))
    step, n, rho_true = 1.0, None, None
    y = brdf3d(HeightField(z), 90.0, step)
t0 = time.perf_counter(); c0 = time.process_time()
# the default 20 s of counted work; the wall-clock guard raised (as `estimate --wall-guard`) so
# that a loaded machine cannot cut the work short: the figures are the counted work's
opts = MeasuredOptions(quantity="brdf3d", ior=n, guard_s=600.0)
est = estimate_measured(y, step, opts)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
est2 = estimate_measured(y, step, opts)
same = bool(np.array_equal(est.profile.x, est2.profile.x) and np.array_equal(est.profile.z, est2.profile.z))
r = est.report()
print(json.dumps({
    "samples": int(np.isfinite(y).sum()), "cells": int(y.size), "regime": est.regime,
    "facets": est.profile.n_facets, "wall_s": wall, "cpu_s": cpu,
    "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "lobe_worst": r["lobe_relative_l2"]["worst"], "scale": est.scale,
    "rms_slope": rms_slope(est.profile), "rms_truth": truth,
    "diffuse": est.diffuse_albedo, "diffuse_truth": rho_true, "flags": len(est.flags),
    "peak": float(np.nanmax(y)),
    "deterministic": same, "guard": r["budget"]["wall_clock_guard_fired"],
}))
"""


def run_child(args: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, *args], capture_output=True, text=True, cwd=ROOT,
        timeout=600,
    )  # fmt: skip
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="three lab cases and one field")
    a = ap.parse_args()
    labs = LAB_CASES[1:4] if a.quick else LAB_CASES
    fields = FIELD_CASES[:1] if a.quick else FIELD_CASES
    tmp = Path("/tmp/microbrdf-bench-measured.csv")
    head = (
        f"{'case':34s} {'samples':>7s} {'cells':>6s} {'regime':6s} {'facets':>6s} {'wall s':>6s} "
        f"{'cpu s':>6s} {'RSS MB':>6s} {'lobe':>6s} {'scale':>6s} {'slope err':>9s} "
        f"{'floor fit/true':>15s} {'det':>4s}"
    )
    print(head)
    for model, alpha, step, ninc, ior, floor in labs:
        name = f"{model} a={alpha} {step}° {ninc}inc n={ior} floor={floor:g}"
        r = run_child(["lab", model, str(alpha), str(step), str(ninc), ior, str(floor), str(tmp)])
        _row(name, r)
    for name, cx, cy, sec, rms in fields:
        r = run_child(["field", str(cx), str(cy), str(sec), str(rms)])
        _row(f"3-D field {name} (rms {rms})", r)


def _row(name: str, r: dict) -> None:
    if "error" in r:
        print(f"{name:34s} ERROR {r['error']}")
        return
    slope = f"{r['rms_slope'] / r['rms_truth'] - 1:+.1%}" if r["rms_truth"] is not None else "-"
    # the floor as a fraction of the peak (rho/pi / max f): fitted / true
    floor = (
        f"{r['diffuse'] / np.pi / r['peak']:.1e}/{r['diffuse_truth'] / np.pi / r['peak']:.0e}"
        if r.get("diffuse_truth") is not None
        else "-"
    )
    print(
        f"{name:34s} {r['samples']:7d} {r['cells']:6d} {r['regime']:6s} {r['facets']:6d} "
        f"{r['wall_s']:6.1f} {r['cpu_s']:6.1f} {r['rss_mb']:6.0f} {r['lobe_worst']:6.1%} "
        f"{r['scale']:6.3f} {slope:>9s} {floor:>15s} {'yes' if r['deterministic'] else 'NO':>4s}"
        + (" guard!" if r["guard"] else "")
    )


if __name__ == "__main__":
    main()
