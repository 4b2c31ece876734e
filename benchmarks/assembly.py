"""The paper's 3-D test (figs. 9–11) and the speed of the assembly (microbrdf issue 7).

Target: assembly of 19 planes of 8-facet sections in <= 1 s (the assembly itself, given the
per-plane estimates). Also prints the numbers of the paper's rotated structure: one 8-facet
cross-section in every plane theta = 9°, 18°, … 171° (a surface of revolution about x), its V per
plane from the flatland model, one estimate per plane, the registration and the reproduction of
every plane's V. docs/assembly.md quotes the output.

Run: .venv/bin/python benchmarks/assembly.py [--repeat 5] [--write DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from estimation.assembly import (  # noqa: E402
    PlaneEstimates,
    PlaneOptions,
    assemble,
    estimate_planes,
    reproduction,
)
from estimation.csvio import BrdfTable  # noqa: E402
from estimation.forward import visible_measure  # noqa: E402
from estimation.grid import grid_angles  # noqa: E402
from estimation.profile import Profile  # noqa: E402
from estimation.structure3d import Structure3D  # noqa: E402

STEP = 2.0
# an 8-facet section of the random generator (estimation.experiment, seed 11, 2° grid)
ALPHA = [19.0, 121.0, 34.0, 104.0, 102.0, 131.0, 33.0, 88.0]
LENGTH = [1.448, 1.122, 0.869, 1.011, 1.163, 0.775, 0.638, 1.288]
# a 5-facet one (the tests' section): the estimator handles it with noise in ~40 ms a plane
# (the 8-facet one takes ~13 s a plane with noise)
ALPHA5 = [69.0, 20.0, 94.0, 107.0, 25.0]
LENGTH5 = [0.644, 0.744, 0.857, 0.561, 1.37]
THETAS = np.arange(1, 20) * 9.0  # 19 planes


def section(alpha=ALPHA, length=LENGTH) -> Profile:
    a = np.radians(alpha)
    w = np.stack([np.multiply(length, np.sin(a)), -np.multiply(length, np.cos(a))], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    return Profile(v[:, 0], v[:, 1])


def table(grids, thetas) -> BrdfTable:
    phi = grid_angles(STEP)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    n = pi.size
    return BrdfTable(
        np.tile(pi.ravel(), len(grids)),
        np.tile(pr.ravel(), len(grids)),
        np.concatenate([g.ravel() for g in grids]),
        np.repeat(np.asarray(thetas, float), n),
        STEP,
    )


def best_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def off_vertices(points, prof) -> np.ndarray:
    verts = np.stack([prof.x, prof.z], 1)
    return np.linalg.norm(points[:, None] - verts[None], axis=2).min(axis=1)


def paper_test(repeat: int, truth: Profile, noise: float, write: Path | None) -> None:
    radius = 1.0 - truth.z.min()
    V = visible_measure(truth, STEP)
    rng = np.random.default_rng(4)
    sigma = noise * V.max()
    grids = [V + rng.normal(0, sigma, V.shape) if noise else V for _ in THETAS]
    label = f"noise σ = {noise:g}·max V" if noise else "exact"
    print(f"\n## Paper's rotated structure, {truth.n_facets} facets, 19 planes, 2° grid, {label}")
    t = time.perf_counter()
    shared = estimate_planes(table(grids, THETAS))
    print(f"theta test: {shared.theta_test.message}  [{time.perf_counter() - t:.2f} s]")
    t = time.perf_counter()
    pe = estimate_planes(table(grids, THETAS), PlaneOptions(estimate_every_plane=True))
    t_est = time.perf_counter() - t
    print(f"per-plane estimates (19): {t_est:.2f} s ({t_est / 19 * 1e3:.0f} ms a plane)")
    facets = {len(e.faces) for e in pe.estimates}
    res = max(e.residual_max for e in pe.estimates) / V.max()
    print(f"facets found per plane: {sorted(facets)}; worst estimate residual {res:.2e} of max V")
    tol = 0.05 if noise else 1e-6  # "on a section": within this distance of a vertex
    on = [float(np.mean(off_vertices(e.occluders_abs, e.profile) < tol)) for e in pe.estimates]
    cross = 0.0
    for e in pe.estimates:
        real = e.occluders_abs[off_vertices(e.occluders_abs, e.profile) < tol]
        for o in pe.estimates:
            if len(real):
                cross = max(cross, float(off_vertices(real, o.profile).max()))
    print(
        f"occluders per plane: {min(len(e.occluders_abs) for e in pe.estimates)}–"
        f"{max(len(e.occluders_abs) for e in pe.estimates)}; on the own section: "
        f"{min(on):.0%}–{max(on):.0%}; those on a section lie on every other plane's section "
        f"within {cross:.2e}"
    )
    s = assemble(pe, base=1.0)
    t_asm = best_time(lambda: assemble(pe, base=1.0), repeat)
    resid = np.array([x.residual for x in s.sections])
    offs = np.array([x.offset for x in s.sections])
    print(
        f"assembly: {t_asm * 1e3:.1f} ms; methods {sorted({x.method for x in s.sections})}; "
        f"registration residual max {np.nanmax(resid):.2e}, median {np.nanmedian(resid):.2e}; "
        f"offset spread {np.ptp(offs, axis=0).max():.2e}"
    )
    rows = reproduction(s, pe)
    print(
        f"reproduction of each plane's V: max |ΔV| / max V = "
        f"{max(r['relative'] for r in rows):.2e} (placed sections), "
        f"{max(r['loft_relative'] for r in rows):.2e} (lofted sections); "
        f"rms {max(r['section_rms'] for r in rows):.2e}"
    )
    first = next(x for x in s.sections if x.method in ("reference", "shared"))
    x0 = s.x_grid - first.profile.x[0]  # the reference plane's origin is its first vertex
    t_true = np.interp(x0, truth.x, truth.z + radius)
    err = float(np.abs(s.loft_t - t_true[None]).max())
    print(f"against the rotated true section: max |t − t_true| on the loft grid {err:.2e}")
    ref = Structure3D.revolved(truth.translated(0.0, radius), THETAS)
    if ref.mesh.vertices.shape == s.mesh.vertices.shape:
        dist = np.abs(ref.mesh.vertices - s.mesh.vertices).max()
        print(f"  mesh vertices against the rotated true mesh: max coordinate error {dist:.2e}")
    print(f"mesh: {len(s.mesh.vertices)} vertices, {len(s.mesh.faces)} triangles")
    if write is not None:
        write.mkdir(parents=True, exist_ok=True)
        stem = f"rotated{truth.n_facets}" + ("-noisy" if noise else "")
        s.to_ply(write / f"{stem}.ply")
        s.to_stl(write / f"{stem}.stl")
        print(f"wrote {write / stem}.ply and .stl")


def speed(repeat: int) -> None:
    """19 distinct sections: the 8-facet section shifted by a random offset in every plane, its
    occluders jittered by 1e-4 and two spurious occluders added per plane."""
    V = visible_measure(section(), STEP)
    e = estimate_planes(table([V, V], [30.0, 60.0])).estimates[0]
    rng = np.random.default_rng(9)
    ests = []
    shifts = rng.uniform(-2, 2, (THETAS.size, 2))
    for d in shifts:
        occ = e.occluders_abs + d + rng.normal(0, 1e-4, e.occluders_abs.shape)
        junk = rng.uniform(-1, 8, (2, 2))
        ests.append(
            replace(e, profile=e.profile.translated(*d), occluders_abs=np.vstack([occ, junk]))
        )
    planes = PlaneEstimates.from_estimates(THETAS, ests, STEP)
    s = assemble(planes, tol=1e-3)
    t = best_time(lambda: assemble(planes, tol=1e-3), repeat)
    ref = next(k for k, x in enumerate(s.sections) if x.method == "reference")
    err = max(np.abs(x.offset - (shifts[ref] - shifts[k])).max() for k, x in enumerate(s.sections))
    resid = np.array([x.residual for x in s.sections])
    print("\n## Speed: 19 planes, 8-facet sections, shifted, jittered occluders + 2 outliers each")
    print(
        f"assembly: {t * 1e3:.1f} ms (target <= 1000 ms); offset error max {err:.2e}; "
        f"residual median {np.nanmedian(resid):.2e} (jitter 1e-4 per coordinate)"
    )
    for n_planes in (37, 73):
        th = np.linspace(1, 179, n_planes)
        many = PlaneEstimates.from_estimates(
            th, [ests[k % len(ests)] for k in range(n_planes)], STEP
        )
        tm = best_time(lambda many=many: assemble(many, tol=1e-3), max(1, repeat // 2))
        print(f"  {n_planes} planes: {tm * 1e3:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--write", type=Path, default=None, help="write the PLY/STL of the example")
    args = ap.parse_args()
    paper_test(args.repeat, section(), 0.0, args.write)
    paper_test(args.repeat, section(ALPHA5, LENGTH5), 0.0, args.write)
    paper_test(args.repeat, section(ALPHA5, LENGTH5), 1e-3, args.write)
    speed(args.repeat)


if __name__ == "__main__":
    main()
