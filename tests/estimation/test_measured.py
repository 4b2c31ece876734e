"""Measured slices: the brdf3d map, lab sampling, the rough regime, honest output.

The data here come from analytic microfacet BRDFs (estimation.microfacet: Beckmann and GGX with
Smith shadowing, a Lambertian floor, noise), not from our own forward model.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from estimation.csvio import read_brdf, read_profile, read_profile_comments
from estimation.forward import visible_measure
from estimation.microfacet import lab_slice
from estimation.quantities import lambert_shape, rms_slope
from tests.estimation.test_slope_law import profile_of_density

METAL = complex(1.2, 7.3)


def _write_zenith(path, ti, to, f):
    rows = "".join(f"{a:.10g},{b:.10g},{v:.12g}\n" for a, b, v in zip(ti, to, f, strict=True))
    path.write_text("theta_i_deg,theta_o_deg,value\n" + rows)


def _gaussian_profile(sigma: float, step: float, n: int = 1900):
    """A stationary profile whose slopes follow a Gaussian of rms ``sigma``."""
    return profile_of_density(lambda p: np.exp(-(p**2) / (2 * sigma**2)), step, n)


def test_signed_zenith_columns_put_the_specular_pair_on_h_90(tmp_path):
    src = tmp_path / "z.csv"
    src.write_text("theta_i_deg,theta_o_deg,value\n30,30,2\n30,-10,1\n45,45,3\n")
    t = read_brdf(src)
    assert t.step_deg == pytest.approx(5.0)
    spec = t.value == 2
    assert t.phi_i[spec][0] == pytest.approx(120) and t.phi_r[spec][0] == pytest.approx(60)
    assert np.all((t.phi_i + t.phi_r)[t.value != 1] == pytest.approx(180))
    assert t.phi_r[t.value == 1][0] == pytest.approx(100)


@pytest.mark.parametrize("step", [0.703125, 0.5, 0.25])
def test_a_handful_of_incidences_on_a_fine_step_is_read_on_that_step(tmp_path, step):
    inc = np.round(np.array([11.25, 33.75, 56.25, 78.75]) / step) * step
    ti, to, f = lab_slice("beckmann", 0.2, step, inc, max_zenith_deg=60)
    src = tmp_path / "lab.csv"
    _write_zenith(src, ti, to, f)
    t = read_brdf(src)
    assert t.step_deg == pytest.approx(step, rel=1e-12)
    grid = t.to_grid()
    assert np.isfinite(grid).sum() == ti.size
    assert np.isfinite(grid).any(axis=1).sum() == inc.size


def _lab_case(tmp_path, model="beckmann", alpha=0.2, step=0.703125, floor=1e-3, seed=1):
    inc = np.round(np.linspace(11.25, 78.75, 7) / step) * step
    ti, to, f = lab_slice(
        model, alpha, step, inc, n=METAL, diffuse_rel=floor, noise_rel=0.01,
        noise_abs_rel=1e-4, seed=seed,
    )  # fmt: skip
    src = tmp_path / f"{model}{alpha}.csv"
    _write_zenith(src, ti, to, f)
    return src, float(np.max(f))


def _hemisphere_albedo(model: str, alpha: float, theta_i: float, n, rho: float) -> float:
    """The directional albedo ∫ f cos θo dωo of the analytic 3-D BRDF f = F·D·G2/(4 cos θi
    cos θo) + ρ/π (estimation.microfacet) at incidence θi (radians), by brute force: a midpoint
    rule on 1600 × 1600 (θo, φo) cells of the whole hemisphere."""
    from estimation.fresnel import fresnel_reflectance
    from estimation.microfacet import _lambda, ndf

    k = 1600
    to = (np.arange(k) + 0.5) * (np.pi / 2) / k
    po = (np.arange(k) + 0.5) * 2 * np.pi / k
    T, P = np.meshgrid(to, po, indexing="ij")
    wi = np.array([np.sin(theta_i), 0.0, np.cos(theta_i)])
    wo = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    h = wo + wi
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    th = np.arccos(np.clip(h[..., 2], -1, 1))
    td = np.arccos(np.clip(h @ wi, -1, 1))
    G = 1.0 / (1.0 + _lambda(model, alpha, theta_i) + _lambda(model, alpha, T))
    f = fresnel_reflectance(td, n) * ndf(model, alpha, th) * G / (4 * np.cos(theta_i) * np.cos(T))
    dw = np.sin(T) * (np.pi / 2 / k) * (2 * np.pi / k)
    return float(np.sum(f * np.cos(T) * dw)) + rho


def test_an_input_brighter_than_physics_allows_is_flagged_with_its_albedo(tmp_path):
    """A calibrated metal (Beckmann α 0.2, n = 1.2+7.3j) plus a floor of albedo 0.21: the
    input itself reflects more than it receives (its albedo, integrated over the hemisphere by
    brute force, is 1.10–1.12). The estimate reproduces it, so it must say that it is not
    physical: its directional albedo at each incidence within 5 % of the input's, and a flag."""
    from estimation.measured import MeasuredOptions, estimate_measured

    src, top = _lab_case(tmp_path)
    t = read_brdf(src)
    est = estimate_measured(
        t.to_grid(), t.step_deg, MeasuredOptions(quantity="brdf3d", ior=METAL, time_budget_s=20)
    )
    rep = est.report()
    rho = np.pi * 1e-3 * top
    truth = {
        k: _hemisphere_albedo("beckmann", 0.2, np.radians(float(k) - 90.0), METAL, rho)
        for k in rep["energy"]["directional_albedo"]
    }
    assert max(truth.values()) > 1.05  # the input's own excess
    for k, a in rep["energy"]["directional_albedo"].items():
        assert a == pytest.approx(truth[k], rel=0.05), k
    assert rep["energy"]["conserved"] is False
    assert any("reflects more than it receives" in f for f in rep["flags"])


def test_rough_regime_on_a_measured_metal_is_physical_and_reproduces_it(tmp_path, capsys):
    # a floor of 2e-4 of the peak (albedo 0.043): with it the calibrated metal reflects 0.96 of
    # the light at most (a floor of 1e-3 would not be physical: the test above)
    src, top = _lab_case(tmp_path, floor=2e-4)
    out, rep = tmp_path / "p.csv", tmp_path / "r.json"
    # a budget the estimate ends inside (it stops on its own), so a loaded test machine's
    # wall-clock guard does not cut it (test_determinism covers a budget's deterministic stop)
    args = [
        "estimate",
        str(src),
        "--quantity",
        "brdf3d",
        "--ior",
        "1.2+7.3j",
        "--time-budget",
        "60",
    ]
    assert main([*args, "--out", str(out), "--report", str(rep)]) == 0
    printed = capsys.readouterr().out
    assert "rough regime" in printed and "warning" not in printed
    r = json.loads(rep.read_text())
    prof = read_profile(out)
    assert r["regime"] == "rough" and "continuum" in r["regime_reason"]
    assert prof.width == pytest.approx(1.0, abs=1e-12)  # a BRDF gives unit width
    assert prof.n_facets <= 2000
    assert r["fresnel"].startswith("metal n = 1.2+7.3j")
    assert r["lobe_relative_l2"]["worst"] < 0.10
    assert r["reproduces_within_noise"] is True
    # Beckmann alpha: rms slope per direction alpha/√2
    assert rms_slope(prof) == pytest.approx(0.2 / np.sqrt(2), rel=0.10)
    # the Lambertian floor: separated and reported (albedo = π × floor)
    assert r["diffuse_albedo"] == pytest.approx(np.pi * 2e-4 * top, rel=0.25)
    assert r["energy"]["conserved"] is True and r["energy"]["max"] < 1.0
    assert r["scale"] == pytest.approx(1.0, abs=0.15)
    # forward(estimate(x)) compares with x: the floor and the index travel in the profile file
    meta = read_profile_comments(out)
    assert float(meta["diffuse_albedo"]) == pytest.approx(r["diffuse_albedo"])
    fwd = tmp_path / "f.csv"
    assert main(["forward", str(out), "--out", str(fwd), "--step-deg", "0.703125",
                 "--quantity", "brdf3d"]) == 0  # fmt: skip
    x, y = read_brdf(src).to_grid(), read_brdf(fwd).to_grid()
    for i in np.flatnonzero(np.isfinite(x).any(axis=1)):
        sel = np.isfinite(x[i]) & (x[i] >= 0.01 * np.nanmax(x[i]))
        assert np.linalg.norm(y[i, sel] - x[i, sel]) / np.linalg.norm(x[i, sel]) < 0.10


def test_the_same_input_gives_the_same_bytes(tmp_path):
    """Counted work, not the clock, ends the estimate: the same bytes twice (the wall-clock
    guard raised so that a loaded machine cannot fire it)."""
    src, _ = _lab_case(tmp_path, "ggx", 0.1, 0.5, 1e-2, seed=3)
    outs = []
    for k in range(2):
        out = tmp_path / f"p{k}.csv"
        args = ["estimate", str(src), "--quantity", "brdf3d", "--time-budget", "8"]
        rep = tmp_path / f"r{k}.json"
        assert main([*args, "--wall-guard", "600", "--out", str(out), "--report", str(rep)]) == 0
        outs.append(out.read_bytes())
        assert not json.loads(rep.read_text())["budget"]["wall_clock_guard_fired"]
    assert outs[0] == outs[1]


def test_a_bad_wall_guard_is_one_line(tmp_path, capsys):
    src, _ = _lab_case(tmp_path, "beckmann", 0.2)
    assert main(["estimate", str(src), "--wall-guard", "-1", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--wall-guard" in err[0]


def test_max_facets_is_never_exceeded(tmp_path):
    src, _ = _lab_case(tmp_path, "beckmann", 0.3)
    out = tmp_path / "p.csv"
    args = ["estimate", str(src), "--quantity", "brdf3d", "--max-facets", "300"]
    assert main([*args, "--out", str(out)]) == 0
    assert read_profile(out).n_facets <= 300


def test_an_estimate_that_misses_the_data_says_so_in_one_line(tmp_path, capsys):
    """The paper's join forced on a continuum of normals cannot reproduce it: a best estimate is
    written, exit 0, and one warning line and the report's flags say so."""
    src, _ = _lab_case(tmp_path, "beckmann", 0.3)
    out, rep = tmp_path / "p.csv", tmp_path / "r.json"
    args = ["estimate", str(src), "--quantity", "brdf3d", "--regime", "paper"]
    assert main([*args, "--time-budget", "2", "--out", str(out), "--report", str(rep)]) == 0
    warnings = [x for x in capsys.readouterr().out.splitlines() if x.startswith("warning:")]
    assert any("does not reproduce the input within its noise" in w for w in warnings)
    r = json.loads(rep.read_text())
    assert r["reproduces_within_noise"] is False and r["flags"]
    assert read_profile(out).width == pytest.approx(1.0, abs=1e-12)


def test_forward_adds_the_declared_floor_and_none_removes_it(tmp_path):
    prof = tmp_path / "p.csv"
    prof.write_text("# diffuse_albedo: 0.5\nx,z\n0,0\n1,-0.3\n2,0\n")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    base = ["forward", str(prof), "--step-deg", "5", "--quantity", "brdf3d"]
    assert main([*base, "--out", str(a)]) == 0
    assert main([*base, "--out", str(b), "--diffuse", "none"]) == 0
    fa, fb = read_brdf(a).value, read_brdf(b).value
    assert np.allclose(fa - fb, 0.5 / np.pi, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--ior", "nan"], "not a refractive index"),
        (["--plot", "x.qqq"], "--plot writes"),
        (["--plot", "no/such/dir/x.png"], "does not exist"),
        (["--max-facets", "0"], "--max-facets"),
    ],
)
def test_bad_options_are_one_line_and_exit_2(tmp_path, capsys, extra, message):
    src, _ = _lab_case(tmp_path, "beckmann", 0.2)
    code = main(["estimate", str(src), "--out", str(tmp_path / "o.csv"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_convert_writes_phi_columns_on_the_grid(tmp_path):
    src = tmp_path / "lab.csv"
    src.write_text("inc,det,brdf\n30,30,2\n30,-10,1\n45,45,3\n")
    out = tmp_path / "o.csv"
    assert main(["convert", str(src), "--out", str(out), "--columns", "inc,det,brdf"]) == 0
    t = read_brdf(out)
    assert sorted(zip(t.phi_i, t.phi_r, t.value, strict=True)) == [
        (120.0, 60.0, 2.0),
        (120.0, 100.0, 1.0),
        (135.0, 45.0, 3.0),
    ]


def _field(n, corr_x, corr_y, rms_x, seed, second=None):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.standard_normal((n, n)), (corr_y, corr_x), mode="wrap")
    if second is not None:  # a second, finer scale on top
        z = z / np.std(np.diff(z, axis=1)) + second * gaussian_filter(
            rng.standard_normal((n, n)), 1.5, mode="wrap"
        ) / np.std(np.diff(gaussian_filter(rng.standard_normal((n, n)), 1.5, mode="wrap"), axis=1))
    return z * rms_x / np.std(np.diff(z, axis=1))


def test_rms_slope_of_a_3d_height_field_in_the_plane():
    """A 3-D Gaussian height field (128 × 128, 32k mirror triangles) through the 3-D ray caster
    (forward3d), in the xz plane: the estimate's rms slope is the field's in x within 10 %, and
    the fitted absolute scale is near 1 (the brdf3d map's Gaussian case, docs/brdf3d.md).
    Anisotropic and two-scale fields: benchmarks/measured.py."""
    from estimation.forward3d import HeightField, brdf3d
    from estimation.measured import MeasuredOptions, estimate_measured

    z = _field(128, 4.0, 4.0, 0.2, seed=7)
    truth = float(np.sqrt(np.mean(np.diff(z, axis=1) ** 2)))
    f3 = brdf3d(HeightField(z), 90.0, 1.0)
    est = estimate_measured(f3, 1.0, MeasuredOptions(quantity="brdf3d", time_budget_s=10))
    assert est.regime == "rough"
    assert rms_slope(est.profile) == pytest.approx(truth, rel=0.10)
    assert est.profile.width == pytest.approx(1.0, abs=1e-12)


def test_a_hidden_crevasse_is_raised_to_the_shallowest_depth_the_data_allow():
    """A deep slot no light reaches leaves V unchanged, so V cannot fix its depth: the output
    shows the shallowest depth that keeps the residual (here: none at all)."""
    from estimation.experiment import instrument_mask
    from estimation.measured import _shallowest_fillers
    from estimation.profile import Profile

    x = np.array([0.0, 1.0, 2.0, 2.00001, 2.00002, 3.0, 4.0])
    z = np.array([0.0, -0.6, -0.6, -6.0, -0.6, -0.6, 0.0])  # a slot 5.4 deep, 2e-5 wide
    slot = Profile(x, z)
    truth = Profile(np.delete(x, 3), np.delete(z, 3))
    mask = instrument_mask(1.0)
    V = np.where(mask, visible_measure(truth, 1.0), np.nan)
    assert np.nanmax(np.abs(visible_measure(slot, 1.0) - V)) <= 2e-5 * np.nanmax(V)
    out, left, raised = _shallowest_fillers(slot, [3], V, mask, 1.0, np.zeros_like(V))
    assert raised == 1 and left == []
    assert out.n_facets == truth.n_facets
    assert float(out.z.min()) == pytest.approx(-0.6)


def test_a_single_sample_is_estimated_and_a_pure_floor_is_named(tmp_path, capsys):
    """One sample is all facet light (no floor is guessed from a handful of samples); data a
    Lambertian floor explains entirely leave nothing for facets, and the message says so."""
    one = tmp_path / "one.csv"
    one.write_text("phi_i_deg,phi_r_deg,value\n60,120,1\n")
    assert main(["estimate", str(one), "--out", str(tmp_path / "p.csv")]) == 0
    assert read_profile(tmp_path / "p.csv").n_facets >= 1
    step = 2.0
    phi = np.arange(step, 180.0, step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    lam = lambert_shape("brdf", pi, pr, step)
    flat = tmp_path / "flat.csv"
    with open(flat, "w") as fh:
        fh.write("phi_i_deg,phi_r_deg,value\n")
        fh.writelines(
            f"{a:g},{b:g},{0.3 * v:.12g}\n"
            for a, b, v in zip(pi.ravel(), pr.ravel(), lam.ravel(), strict=True)
        )
    capsys.readouterr()
    assert (
        main(["estimate", str(flat), "--quantity", "brdf", "--out", str(tmp_path / "q.csv")]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "diffuse floor" in err and "nothing is left for facets" in err


def _ray_cast_section(seed: int) -> np.ndarray:
    """A few-facet section (3–6) through the 3-D ray caster (estimation.experiment
    ray_cast_section: sampled at 240 heights, six rows of slightly different relief), with 1 %
    multiplicative noise."""
    from estimation.experiment import GeneratorSettings, random_section, ray_cast_section

    rng = np.random.default_rng(1000 + seed)
    prof = random_section(rng, 1.0, GeneratorSettings(n_min=3, n_max=6))
    V3 = ray_cast_section(prof, rng)
    return V3 * (1 + 0.01 * rng.standard_normal(V3.shape))


def test_a_local_misfit_is_flagged_though_the_rms_is_small():
    """A ray-cast 3-facet surface (seed 7) whose paper-regime estimate misses part of the data
    (relative L2 10 %, up to 24 % of max V) while the rms over the whole grid, most of it zeros
    the estimate matches, is 2.1 σ: the report must not say it reproduces the data. And a
    section the estimate does fit (seed 0, relative L2 at the noise) stays unflagged."""
    from estimation.measured import MeasuredOptions, estimate_measured

    for seed, misfit in ((7, True), (0, False)):
        data = _ray_cast_section(seed)
        est = estimate_measured(data, 1.0, MeasuredOptions(time_budget_s=10.0))
        rep = est.report()
        rel = float(np.sqrt(np.sum((est.model - data) ** 2) / np.sum(data**2)))
        assert est.regime == "paper"
        assert (rel > 0.05) == misfit, rel
        assert rep["reproduces_within_noise"] is (not misfit), (seed, rep["flags"])
        if misfit:
            assert rep["residual_rms_sigma"] < 3.0  # the rms alone would have passed it
            assert any("samples off by more than 5 σ" in f for f in rep["flags"])


def test_local_misfit_counts_samples_beyond_five_sigma():
    from estimation.measured import local_misfit

    z = np.abs(np.random.default_rng(0).standard_normal(40_000))  # pure noise: none beyond 5
    assert local_misfit(z) is None
    z[:40] = 6.0  # 40 = 0.1 % of the samples: still allowed
    assert local_misfit(z) is None
    z[:41] = 7.5
    msg = local_misfit(z)
    assert msg is not None and msg.startswith("41 of 40000 samples") and "7.5 σ" in msg


def test_the_wall_clock_guard_of_the_paper_regime_is_flagged():
    """--wall-guard reaches the paper regime's estimator, and when it stops it early the report
    says so (before, the paper stage ran under its own guard, and a firing went unreported)."""
    from estimation.measured import MeasuredOptions, estimate_measured

    data = _ray_cast_section(3)
    est = estimate_measured(data, 1.0, MeasuredOptions(time_budget_s=10.0, guard_s=0.05))
    assert est.regime == "paper"
    assert any("wall-clock guard" in f for f in est.report()["flags"])
