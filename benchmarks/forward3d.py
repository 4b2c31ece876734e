"""Benchmark of the 3-D forward model (issue 7) and its distance from the cross-section model.

Target: a 128 × 128 height field, one plane at a 1° grid, in <= 30 s on the 2-core machine.
Prints the times (random smooth field in planes 90° and 60°; the worst case, an extruded surface
in the plane 90°, where every triangle is in some bin), the agreement of the extruded case with
the flatland model, and the cross-section model's distance from the 3-D truth for a few
non-extruded surfaces (docs/forward3d.md). ``--write-surfaces DIR`` also saves those surfaces as
.npy files for ``microbrdf forward3d``.
Run: .venv/bin/python benchmarks/forward3d.py [--write-surfaces DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter, gaussian_filter1d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from estimation.forward import visible_measure  # noqa: E402
from estimation.forward3d import (  # noqa: E402
    DEFAULT_SAMPLES,
    HeightField,
    compare_cross_section,
    visible_measure3d,
)
from estimation.profile import Profile  # noqa: E402

TARGET_S = 30.0


def smooth_field(n: int, rms_slope: float, corr: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.normal(0.0, 1.0, (n, n)), corr, mode="wrap")
    return z * rms_slope / np.std(np.gradient(z)[1])


def smooth_profile(n: int, rms_slope: float, corr: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = gaussian_filter1d(rng.normal(0.0, 1.0, n), corr, mode="wrap")
    return p * rms_slope / np.std(np.gradient(p))


def surfaces(n: int = 64) -> dict[str, np.ndarray]:
    """The non-extruded test surfaces of docs/forward3d.md (heights at unit spacing)."""
    x = np.arange(n, dtype=float)
    c = (n - 1) / 2.0
    groove = np.clip(np.abs(x - c) - 12.0, -12.0, 0.0) * 0.8  # V-groove, walls of slope 0.8
    wave = 0.8 * np.abs(x % 16.0 - 8.0)  # triangle wave of slope ±0.8
    return {
        "extruded-groove": np.tile(groove, (n, 1)),
        "crossed-grooves": np.minimum(groove[None, :], groove[:, None]),
        "egg-crate": wave[None, :] + wave[:, None],
        "random-smooth": smooth_field(n, 0.3, 3.0, seed=1),
        "random-anisotropic": gaussian_filter(
            np.random.default_rng(2).normal(0.0, 1.0, (n, n)), (12.0, 2.0), mode="wrap"
        )
        * 6.0,
    }


def timed(fn) -> tuple[float, object]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--write-surfaces", type=Path, default=None)
    args = ap.parse_args()

    visible_measure3d(HeightField(np.zeros((3, 3))), 90.0, 10.0)  # compile / load the cache
    print(f"3-D forward model, 128 x 128 height field, 1° grid, samples {DEFAULT_SAMPLES}")
    hf = HeightField(smooth_field(128, 0.3, 4.0, seed=0))
    for theta in (90.0, 60.0):
        t, _ = timed(lambda th=theta: visible_measure3d(hf, th, 1.0))
        ok = "PASS" if t <= TARGET_S else "FAIL"
        print(f"  random smooth field (rms slope 0.3), plane {theta:g}°: {t:6.2f} s  {ok}")
    p = smooth_profile(128, 0.3, 4.0, seed=0)
    ext = HeightField.extruded(p, 128)
    t, V3 = timed(lambda: visible_measure3d(ext, 90.0, 1.0))
    ok = "PASS" if t <= TARGET_S else "FAIL"
    print(f"  extruded profile (worst case: every triangle in a bin), plane 90°: {t:6.2f} s  {ok}")
    V = visible_measure(Profile(np.arange(128.0), p), 1.0)
    err = np.abs(V3 / ext.width_y - V).max() / V.max()
    print(f"    |V3/W_y - V_flatland| max / max V = {err:.1e}")
    t4, _ = timed(lambda: visible_measure3d(ext, 90.0, 1.0, samples=4))
    print(f"    same with --samples 4: {t4:6.2f} s")

    print("cross-section model against 3-D truth, plane 90°, 64 x 64 fields, 1° grid")
    head = ("surface", "T", "ΣV3/ΣVcs", "shape TV", "rel L1", "max rel")
    print("  {:<20} {:>4} {:>9} {:>9} {:>8} {:>8}".format(*head))
    for name, z in surfaces().items():
        if args.write_surfaces is not None:
            args.write_surfaces.mkdir(parents=True, exist_ok=True)
            np.save(args.write_surfaces / f"{name}.npy", z)
        for tilt in (1.0, 5.0):
            c = compare_cross_section(HeightField(z), 1.0, tilt)
            print(
                f"  {name:<20} {tilt:4g} {c.total_ratio:9.3f} {c.shape_distance:9.3f} "
                f"{c.rel_l1:8.3f} {c.max_rel:8.3f}"
            )
    print("extruded groove in tilted planes (3-D truth; the flatland slice would be p / sin θ)")
    z = surfaces()["extruded-groove"]
    for theta in (80.0, 60.0):
        V3 = visible_measure3d(HeightField(z), theta, 1.0)
        print(f"  plane {theta:g}°: ΣV3 = {V3.sum():.3g}")


if __name__ == "__main__":
    main()
