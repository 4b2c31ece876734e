"""The paper's 3-D test (figs. 9–11) and the speed of the assembly (microbrdf issue 7).

Target: assembly of 19 planes of 8-facet sections in <= 1 s (the assembly itself, given the
per-plane estimates). Also prints the numbers of the paper's rotated structure: one 8-facet
cross-section in every plane theta = 9°, 18°, … 171° (a surface of revolution about x), its V per
plane from the flatland model, one estimate per plane, the registration and the reproduction of
every plane's V. docs/assembly.md quotes the output.

Run: .venv/bin/python benchmarks/assembly.py [--repeat 5] [--write DIR]

Issue 26 (rough surfaces; docs/benchmarks.md "3-D structures of rough surfaces"):

    .venv/bin/python benchmarks/assembly.py --rough [--work DIR] [--scaling 3 9 19] [--loft 3 9 19]

* ``--rough``: a non-Gaussian rough height field (256 × 256, rms slope 0.12, slope kurtosis ≈ 10:
  a Gaussian random field times a lognormal envelope, synthesised here and nowhere else), its
  in-plane BRDF slices (1/sr, metal 1.2+7.3j, 1° grid, 7 incidences) in the planes θ = 80, 90,
  100° read as azimuths ψ = θ − 90° (the field turned by ψ, `microbrdf forward3d` in its plane
  90°), then ``microbrdf estimate PLANES.csv --out S.ply`` under ``/usr/bin/time -v`` (wall,
  CPU, peak RSS), the structure's directional rms slopes against the truth's, and each plane's
  BRDF recomputed from the structure's height map (S.gsf, turned by ψ, forward3d) against the
  input slice (relative L2 per incidence on the lobe, one scale: estimation.measured.lobe_misfit).
* ``--scaling K ...``: K planes of analytic GGX slices (rough sections; ``--time-budget 5`` a
  plane) through the same command: wall, CPU and peak RSS per K and the fitted growth law.
* ``--loft K ...``: the registration + loft (``assemble``) of K planes of 2000-facet sections
  (the vertex fallback, k-d tree): time and peak traced memory.
"""

from __future__ import annotations

import argparse
import os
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


# ---------------------------------------------------------------------------------------------
# Issue 26: rough surfaces


METAL = "1.2+7.3j"
INCIDENCES = [95, 105, 115, 125, 135, 145, 155]  # phi_i (degrees): zenith 5°–65°
ROUGH_THETAS = [80.0, 90.0, 100.0]


def rough_truth(n=256, seed=26, corr=6.0, kappa=0.75, slope=0.12, env=4.0) -> np.ndarray:
    """The test surface, independent of estimation/: a random-phase Gaussian field g (Gaussian
    spectrum, correlation `corr` nodes) times a lognormal envelope exp(kappa·u) (u a Gaussian
    field of correlation env·corr): slopes ≈ envelope × Gaussian, a continuous scale mixture
    with kurtosis ≈ 3·exp(4·kappa²) ≈ 11; scaled to rms slope `slope` along x (unit spacing)."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(n)
    K2 = k[None, :] ** 2 + k[:, None] ** 2

    def field(c):
        amp = np.exp(-0.25 * K2 * (2 * np.pi * c) ** 2)
        ph = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
        g = np.real(np.fft.ifft2(amp * ph))
        return g / g.std()

    z = field(corr) * np.exp(kappa * field(env * corr))
    return z * slope / np.sqrt(np.mean(np.diff(z, axis=1) ** 2))


def _timed(cmd: list[str], cwd: Path) -> dict:
    """Run `cmd` under /usr/bin/time -v: wall and CPU seconds, peak RSS (MiB), exit status."""
    import subprocess

    r = subprocess.run(
        ["/usr/bin/time", "-v", *cmd], cwd=cwd, capture_output=True, text=True, check=False
    )
    info = {"exit": r.returncode, "stdout": r.stdout}
    for line in r.stderr.splitlines():
        key, _, val = line.strip().partition(": ")
        if key == "Elapsed (wall clock) time (h:mm:ss or m:ss)":
            parts = [float(x) for x in val.split(":")]
            info["wall_s"] = sum(v * 60 ** (len(parts) - 1 - k) for k, v in enumerate(parts))
        elif key == "User time (seconds)":
            info["user_s"] = float(val)
        elif key == "System time (seconds)":
            info["sys_s"] = float(val)
        elif key == "Maximum resident set size (kbytes)":
            info["rss_mib"] = float(val) / 1024
    if r.returncode:
        info["stderr"] = r.stderr[-2000:]
    return info


def _microbrdf() -> str:
    return str(Path(sys.executable).with_name("microbrdf"))


def _slice_rows(path: Path, theta: float) -> list[str]:
    from estimation.csvio import read_brdf

    t = read_brdf(path)
    keep = np.isin(np.round(t.phi_i, 6), INCIDENCES)
    return [
        f"{a:g},{b:g},{float(v)!r},{theta:g}"
        for a, b, v in zip(t.phi_i[keep], t.phi_r[keep], t.value[keep], strict=True)
    ]


def _forward_plane(z: np.ndarray, dx: float, psi: float, work: Path, stem: str) -> Path:
    """The in-plane 3-D BRDF (1/sr) of the field in its vertical plane of azimuth psi."""
    import subprocess

    from estimation.rough3d import rotated

    np.save(work / f"{stem}.npy", rotated(z, dx, psi))
    out = work / f"{stem}.csv"
    cmd = [_microbrdf(), "forward3d", str(work / f"{stem}.npy"), "--theta-deg", "90",
           "--spacing", repr(dx), "--out", str(out), "--quantity", "brdf",
           "--ior", METAL]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def rough_case(work: Path) -> dict:
    from estimation.csvio import read_brdf
    from estimation.grid import grid_angles
    from estimation.heightmap import read_gsf
    from estimation.measured import lobe_misfit
    from estimation.rough3d import directional_slopes, slope_stats

    work.mkdir(parents=True, exist_ok=True)
    z = rough_truth()
    dx = 10e-6 / 255  # a 10 µm field (only slopes count)
    z = z * dx
    print("\n## Rough surface, 3 planes (issue 26)")
    truth = {}
    for t in ROUGH_THETAS:
        st = slope_stats(directional_slopes(z, dx, dx, t - 90.0))
        truth[t] = st
        print(
            f"truth, azimuth {t - 90:+g}°: rms slope {st['rms']:.4f}, kurtosis {st['kurtosis']:.1f}"
        )
    planes = work / "planes.csv"
    if not planes.exists():
        rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
        for t in ROUGH_THETAS:
            rows += _slice_rows(_forward_plane(z, dx, t - 90.0, work, f"truth-{t:g}"), t)
        planes.write_text("\n".join(rows) + "\n")
    cmd = [_microbrdf(), "estimate", str(planes), "--out", str(work / "S.ply"),
           "--quantity", "brdf3d", "--ior", METAL, "--report", str(work / "S.json")]  # fmt: skip
    run = _timed(cmd, work)
    print(" ".join(["microbrdf", *cmd[1:]]))
    print(
        f"estimate: exit {run['exit']}, wall {run.get('wall_s', 0):.1f} s, CPU "
        f"{run.get('user_s', 0) + run.get('sys_s', 0):.1f} s, peak RSS {run.get('rss_mib', 0):.0f} "
        f"MiB (of the largest process); load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} CPUs"
    )
    if run["exit"]:
        print(run.get("stderr", ""))
        return run
    g = read_gsf(work / "S.gsf")
    zs, sdx = g.z.astype(float), g.dx
    table = read_brdf(planes)
    phi = grid_angles(table.step_deg)
    rows = []
    for t in ROUGH_THETAS:
        got = slope_stats(directional_slopes(zs, sdx, sdx, t - 90.0))
        y = table.plane(t).to_grid()
        f3 = read_brdf(_forward_plane(zs, sdx, t - 90.0, work, f"structure-{t:g}")).to_grid()
        f3 = np.where(np.isfinite(y), f3, np.nan)
        lobe = lobe_misfit(np.nan_to_num(f3), y, np.isfinite(y), phi)
        rows.append((t, got, lobe["worst"], lobe["scale"]))
        err = got["rms"] / truth[t]["rms"] - 1
        print(
            f"plane {t:g} (azimuth {t - 90:+g}°): structure rms slope {got['rms']:.4f} "
            f"({err:+.1%} vs truth), kurtosis {got['kurtosis']:.1f}; forward3d of the structure "
            f"vs the input: worst incidence {lobe['worst']:.1%} relative L2 on the lobe (scale "
            f"{lobe['scale']:.3f})"
        )
    run["planes"] = rows
    return run


def _ggx_planes(path: Path, thetas) -> None:
    from estimation.fresnel import parse_index
    from estimation.microfacet import inplane_brdf

    n = parse_index(METAL)
    phi = np.arange(1.0, 180.0)
    rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for t in thetas:
        alpha = 0.12 * (1.0 + 0.15 * np.cos(np.radians(2 * (t - 90.0))))  # mildly anisotropic
        for a in INCIDENCES:
            f = inplane_brdf("ggx", alpha, np.full(phi.size, float(a)), phi, n)
            rows += [f"{a:g},{b:g},{float(v)!r},{t:g}" for b, v in zip(phi, f, strict=True)]
    path.write_text("\n".join(rows) + "\n")


def rough_scaling(work: Path, counts) -> None:
    work.mkdir(parents=True, exist_ok=True)
    print("\n## Rough planes: time and memory against the number of planes (issue 26)")
    ks, walls, cpus, rss = [], [], [], []
    for k in counts:
        thetas = np.linspace(10.0, 170.0, k) if k > 3 else np.array(ROUGH_THETAS)
        src = work / f"ggx-{k}.csv"
        _ggx_planes(src, thetas)
        cmd = [_microbrdf(), "estimate", str(src), "--out", str(work / f"ggx-{k}.ply"),
               "--quantity", "brdf3d", "--ior", METAL, "--time-budget", "5"]  # fmt: skip
        r = _timed(cmd, work)
        cpu = r.get("user_s", 0) + r.get("sys_s", 0)
        print(
            f"{k:2d} planes: exit {r['exit']}, wall {r.get('wall_s', 0):6.1f} s, CPU {cpu:6.1f} s, "
            f"peak RSS {r.get('rss_mib', 0):5.0f} MiB (load {os.getloadavg()[0]:.1f})"
        )
        ks.append(k)
        walls.append(r.get("wall_s", 0))
        cpus.append(cpu)
        rss.append(r.get("rss_mib", 0))
    if len(ks) >= 2:
        b, a = np.polyfit(ks, cpus, 1)
        mb, ma = np.polyfit(ks, rss, 1)
        print(
            f"growth: CPU ≈ {a:.1f} s + {b:.1f} s × K; peak RSS ≈ {ma:.0f} MiB + {mb:.1f} MiB × K"
        )


def loft_scaling(counts) -> None:
    import tracemalloc

    from estimation.assembly import section_estimate

    print("\n## Registration + loft of K planes of 2000-facet sections (vertex fallback, k-d tree)")
    rng = np.random.default_rng(4)
    x = np.cumsum(rng.uniform(0.5, 1.5, 2001)) * 1e-3
    zz = np.cumsum(rng.normal(0, 1e-4, 2001))
    base = Profile(x - x[0], zz - zz[0])
    tk, mem = [], []
    for k in counts:
        th = np.linspace(10.0, 170.0, k)
        shifts = rng.uniform(-0.05, 0.05, (k, 2))
        planes = PlaneEstimates.from_estimates(
            th, [section_estimate(base.translated(*d)) for d in shifts], 1.0
        )
        tracemalloc.start()
        t0 = time.perf_counter()
        s = assemble(planes, tol=1e-9)
        dt = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        ref = next(i for i, x in enumerate(s.sections) if x.method == "reference")
        ok = max(
            np.abs(x.offset - (shifts[ref] - shifts[i])).max() for i, x in enumerate(s.sections)
        )
        print(
            f"{k:2d} planes: {dt:.2f} s, peak traced memory {peak:.0f} MiB, mesh "
            f"{len(s.mesh.vertices)} vertices; offsets within {ok:.1e}"
        )
        tk.append(dt)
        mem.append(peak)
    if len(counts) >= 2:
        b, a = np.polyfit(counts, tk, 1)
        print(f"growth: time ≈ {a:.2f} s + {b:.3f} s × K (N = 2000 facets a plane)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--write", type=Path, default=None, help="write the PLY/STL of the example")
    ap.add_argument("--rough", action="store_true", help="the rough-surface case (issue 26)")
    ap.add_argument("--scaling", type=int, nargs="*", default=None, help="plane counts (CLI)")
    ap.add_argument("--loft", type=int, nargs="*", default=None, help="plane counts (assemble)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/microbrdf-assembly"))
    args = ap.parse_args()
    if args.rough or args.scaling or args.loft:
        if args.rough:
            rough_case(args.work)
        if args.scaling:
            rough_scaling(args.work, args.scaling)
        if args.loft:
            loft_scaling(args.loft)
        return
    paper_test(args.repeat, section(), 0.0, args.write)
    paper_test(args.repeat, section(ALPHA5, LENGTH5), 0.0, args.write)
    paper_test(args.repeat, section(ALPHA5, LENGTH5), 1e-3, args.write)
    speed(args.repeat)


if __name__ == "__main__":
    main()
