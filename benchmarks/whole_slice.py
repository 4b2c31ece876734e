"""Benchmark: the whole slice of multi-scale and long-tailed surfaces (issue: real measured BRDFs).

Targets (analytic multi-scale slices): lobe ≤ 5 % at every incidence, off-lobe rms of
ln(model/data) ≤ 0.1, albedo within 0.01 of the truth (0 where there is none), scale within 5 %
of 1 (the slices are calibrated), the estimate's directional albedo ≤ 1; ≤ 30 s.

The data are exact single-scattering BRDFs of isotropic surfaces that our flatland model did not
make: GGX slope mixtures with their exact Smith shadowing (estimation.microfacet
mixture_inplane_brdf), conductor Fresnel n = 1.2+7.3j, 0.5° steps, 7 incidences, 1 % noise and
1e-4 of the peak absolute, a Lambertian floor. Each case runs `microbrdf estimate --quantity brdf3d`
in its own process, as a user would.

Run: .venv/bin/python benchmarks/whole_slice.py
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimation.fresnel import parse_index  # noqa: E402
from estimation.microfacet import lab_slice  # noqa: E402

METAL = "1.2+7.3j"
#: (name, mixture components, floor albedo)
CASES = [
    ("two scales (GGX 0.03 + 0.25), no floor", [("ggx", 0.03, 0.6), ("ggx", 0.25, 0.4)], 0.0),
    ("core 0.02 + glow 0.4, floor 0.03", [("ggx", 0.02, 0.7), ("ggx", 0.4, 0.3)], 0.03),
    ("one GGX 0.15, floor 0.05", [("ggx", 0.15, 1.0)], 0.05),
    ("Beckmann 0.1 + GGX 0.3, floor 0.01", [("beckmann", 0.1, 0.5), ("ggx", 0.3, 0.5)], 0.01),
]


def run_case(name, comps, rho, folder: Path) -> dict:
    step = 0.5
    inc = np.round(np.linspace(10.0, 70.0, 7) / step) * step
    ti, to, f = lab_slice(
        "mixture", comps, step, inc, n=parse_index(METAL), noise_rel=0.01, noise_abs_rel=1e-4,
        seed=4, diffuse_albedo=rho,
    )  # fmt: skip
    src = folder / "slice.csv"
    with open(src, "w") as fh:
        fh.write("theta_i_deg,theta_o_deg,value\n")
        fh.writelines(f"{a:.10g},{b:.10g},{v:.12g}\n" for a, b, v in zip(ti, to, f, strict=True))
    out, rep = folder / "p.csv", folder / "r.json"
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "estimate", str(src), "--quantity", "brdf3d", "--ior",
         METAL, "--out", str(out), "--report", str(rep)],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{name}: estimate failed: {r.stderr.strip()}")
    d = json.loads(rep.read_text())
    g = d["regions"]
    return {
        "name": name,
        "lobe_mean": g["lobe"]["relative_l2_mean"],
        "lobe_worst": g["lobe"]["relative_l2_worst"],
        "off_log": g["off_lobe"]["log_rms"],
        "off_sigma": g["off_lobe"]["residual_rms_sigma"],
        "rho": d["diffuse_albedo"],
        "rho_true": rho,
        "scale": d["scale"],
        "energy": d["energy"]["max"],
        "wall": wall,
        "cpu": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "rss_mb": after.ru_maxrss / 1024,
        "flags": len(d["flags"]),
    }


def main() -> None:
    head = (
        f"{'case':42} {'lobe mean':>9} {'worst':>6} {'off-lobe ln':>11} {'off σ':>6} "
        f"{'albedo (true)':>14} {'scale':>6} {'max albedo':>10} {'wall s':>6} {'CPU s':>6} flags"
    )
    print(head)
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, comps, rho) in enumerate(CASES):
            folder = Path(tmp) / str(k)
            folder.mkdir()
            c = run_case(name, comps, rho, folder)
            print(
                f"{c['name']:42} {c['lobe_mean']:9.2%} {c['lobe_worst']:6.2%} "
                f"{c['off_log']:11.3f} {c['off_sigma']:6.2f} "
                f"{c['rho']:7.4f} ({c['rho_true']:.2f}) {c['scale']:6.3f} {c['energy']:10.3f} "
                f"{c['wall']:6.1f} {c['cpu']:6.1f} {c['flags']}"
            )


if __name__ == "__main__":
    main()
