"""Issue 26: rough planes → a height field with their slope statistics; the k-d tree
registration; the Gwyddion Simple Field height map; forward3d reading it; one-line refusals."""

import struct

import numpy as np
import pytest

from estimation.assembly import (
    MEMORY_CAP,
    PlaneEstimates,
    assemble,
    check_planes_memory,
    dedupe,
    match_points,
    realise_planes,
    section_estimate,
)
from estimation.errors import InputError
from estimation.forward3d import load_heightfield, visible_measure3d
from estimation.heightmap import MAGIC, gsf_bytes, read_gsf, write_gsf
from estimation.profile import Profile
from estimation.rough3d import (
    directional_slopes,
    gradient_covariance,
    realise,
    rotated,
    slope_stats,
)


def one_line(match, fn, *args, **kw):
    with pytest.raises(InputError, match=match) as info:
        fn(*args, **kw)
    assert "\n" not in str(info.value)
    return str(info.value)


# --- registration: the k-d tree against all pairs ---------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_kdtree_matching_equals_all_pairs_on_small_inputs(seed):
    rng = np.random.default_rng(seed)
    B = rng.uniform(0, 5, (rng.integers(6, 14), 2))
    d = rng.uniform(-3, 3, 2)
    n_true = len(B) - 2
    A = np.vstack([B[:n_true] - d + rng.normal(0, 1e-4, (n_true, 2)), rng.uniform(-4, 9, (3, 2))])
    brute = match_points(A, B, 1e-3, method="all-pairs")
    tree = match_points(A, B, 1e-3, method="kdtree")
    assert tree.pairs == brute.pairs
    assert len(brute.pairs) == n_true
    assert np.allclose(tree.offset, brute.offset, rtol=0, atol=1e-12)
    assert tree.rms == pytest.approx(brute.rms, rel=1e-9)
    assert match_points(A, B, 1e-3).pairs == brute.pairs  # auto: all pairs when small


def test_kdtree_matching_scales_to_thousands_of_points():
    rng = np.random.default_rng(11)
    B = np.cumsum(rng.uniform(0.001, 0.002, (4000, 2)) * [1, 0] + [[0, 0]], axis=0)
    B[:, 1] = np.cumsum(rng.normal(0, 1e-3, 4000))  # a rough polyline's vertices
    d = np.array([0.37, -0.05])
    A = B[500:3500] - d
    m = match_points(A, B, 1e-6)  # auto → the k-d tree (3000 × 4000 pairs)
    assert len(m.pairs) == 3000
    assert np.allclose(m.offset, d, atol=1e-12)
    assert all(j == i + 500 for i, j in m.pairs)


def test_dedupe_kdtree_path_merges_like_the_small_one():
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 100, (400, 2))
    pts = np.repeat(centres, 2, axis=0) + rng.normal(0, 1e-6, (800, 2))  # 800 > DEDUPE_SMALL
    big = dedupe(pts, 1e-3)
    small = np.vstack([dedupe(pts[k : k + 2], 1e-3) for k in range(0, 800, 2)])
    assert big.shape == (400, 2)
    assert np.allclose(big, small, atol=1e-15)


def test_assembly_of_large_sections_is_bounded_and_registers():
    """3 planes of 2000-facet sections with no occluders: the vertex fallback, O(N log N)."""
    rng = np.random.default_rng(4)
    x = np.cumsum(rng.uniform(0.5, 1.5, 2001)) * 1e-3
    z = np.cumsum(rng.normal(0, 1e-4, 2001))
    base = Profile(x - x[0], z - z[0])
    shifts = [(0.0, 0.0), (0.1, 0.01), (-0.05, 0.02)]
    ests = [section_estimate(base.translated(*s)) for s in shifts]
    s = assemble(PlaneEstimates.from_estimates([80.0, 90.0, 100.0], ests, 1.0), tol=1e-9)
    offs = {x.theta_deg: x.offset for x in s.sections}
    ref = next(x for x in s.sections if x.method == "reference")
    k_ref = [80.0, 90.0, 100.0].index(ref.theta_deg)
    for t, sh in zip([80.0, 90.0, 100.0], shifts, strict=True):
        assert np.allclose(offs[t], np.subtract(shifts[k_ref], sh), atol=1e-12)
    assert {x.method for x in s.sections} <= {"reference", "vertices"}


def test_too_many_planes_are_refused_before_allocation():
    g = 1799
    k = MEMORY_CAP // (12 * 8 * g * g) + 1
    msg = one_line(
        r"planes of a 1799×1799 grid need about .* GiB \(cap 1 GiB\)", check_planes_memory, k, g
    )
    assert "fewer planes" in msg
    check_planes_memory(20, 179)  # 20 planes at 1°: fine


def test_a_loft_too_large_is_refused_before_it_is_built():
    from estimation.assembly import check_loft_memory
    from estimation.structure3d import PlaneSection

    big = Profile(np.arange(100_001.0), np.zeros(100_001))  # --max-facets 100000
    secs = [PlaneSection(float(t), big) for t in (60, 80, 100, 120)]
    one_line(
        r"the loft of 4 sections .* GiB \(cap 1 GiB\): give fewer planes", check_loft_memory, secs
    )
    check_loft_memory([PlaneSection(float(t), big) for t in range(10, 170, 8)][:1])


# --- the height field of the planes' slope statistics -----------------------------------------


def heavy_profile(rng, sigma, n=2000, kappa=0.5):
    """A profile whose slopes are a lognormal scale mixture of Gaussians (not our synthesis)."""
    s = rng.standard_normal(n) * np.exp(kappa * rng.standard_normal(n))
    s *= sigma / np.sqrt(np.mean(s * s))
    dx = np.full(n, 1.0 / n)
    return Profile(np.concatenate([[0], np.cumsum(dx)]), np.concatenate([[0], np.cumsum(s * dx)]))


def test_height_field_directional_slopes_match_what_was_asked():
    rng = np.random.default_rng(26)
    # three azimuths ψ = −45°, 0°, 45°: σ²(ψ) = c0 + c1 cos 2ψ + c2 sin 2ψ fits them exactly
    thetas, sig = [45.0, 90.0, 135.0], [0.12, 0.10, 0.14]
    profiles = [heavy_profile(rng, s) for s in sig]
    r = realise(thetas, profiles, n=192, seed=1)
    for row, s in zip(r.planes, sig, strict=True):
        psi = np.radians(row["azimuth_deg"])
        d = np.array([np.cos(psi), np.sin(psi)])
        fitted = float(np.sqrt(d @ r.covariance @ d))
        got = slope_stats(directional_slopes(r.z, r.dx, r.dy, row["azimuth_deg"]))
        assert got["rms"] == pytest.approx(row["realised_rms_slope"])
        # the synthesis realises the fitted covariance …
        assert abs(got["rms"] / fitted - 1) < 0.03, (row, fitted)
        # … which the prior toward moderate anisotropy keeps within 12 % of the ask (axis ratio
        # 1.4 asked); the law's shape: heavy tails kept
        assert abs(got["rms"] / s - 1) < 0.12, (row, s)
        assert got["kurtosis"] > 5.0 and row["asked_kurtosis"] > 5.0
    # isotropic input → isotropic field: rms within 6 % in any direction (the split between
    # directions of a heavy-tailed 128² field fluctuates by a few per cent)
    iso = realise([80.0, 90.0, 100.0], [heavy_profile(rng, 0.12) for _ in range(3)], n=128)
    for psi in (0.0, 45.0, 90.0):
        got = slope_stats(directional_slopes(iso.z, iso.dx, iso.dy, psi))["rms"]
        assert got == pytest.approx(0.12, rel=0.06)


def test_realisation_is_deterministic_and_a_true_height_field():
    rng = np.random.default_rng(2)
    profiles = [heavy_profile(rng, 0.2, n=500) for _ in range(2)]
    a = realise([60.0, 120.0], profiles, n=64, seed=3)
    b = realise([60.0, 120.0], profiles, n=64, seed=3)
    assert a.z.tobytes() == b.z.tobytes()
    assert np.isfinite(a.z).all() and a.z.shape == (64, 64)
    assert a.dx == pytest.approx(1 / 63)
    one_line(r"8 to 2048 nodes", realise, [60.0], profiles[:1], n=5000)


def test_gradient_covariance_recovers_an_exact_quadratic_form():
    C0 = np.array([[0.02, 0.004], [0.004, 0.01]])
    psi = np.array([0.0, 60.0, 120.0, 30.0])
    d = np.stack([np.cos(np.radians(psi)), np.sin(np.radians(psi))], 1)
    sig = np.sqrt(np.einsum("ki,ij,kj->k", d, C0, d))
    C = gradient_covariance(psi, sig)
    # the prior pulls toward isotropy by a bounded amount; the mean variance is kept
    assert np.allclose(C, C0, atol=0.25 * np.trace(C0) / 2)
    assert np.trace(C) == pytest.approx(np.trace(C0), rel=0.05)
    # planes 10° apart whose estimates scatter by ±15 %: a moderate anisotropy, not grooves
    C = gradient_covariance([-10.0, 0.0, 10.0], [0.1274, 0.1185, 0.0934])
    ev = np.linalg.eigvalsh(C)
    assert ev.max() / ev.min() < 2.0
    assert np.sqrt(np.trace(C) / 2) == pytest.approx(0.1139, rel=0.02)


def test_rotated_field_of_a_plane_is_exact():
    z = np.add.outer(np.arange(40.0) * 0.1, np.arange(40.0) * 0.3)  # a plane: z = 0.3x + 0.1y
    r = rotated(z, 1.0, 30.0)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    gx = np.diff(r, axis=1)
    assert np.allclose(gx, 0.3 * c + 0.1 * s, atol=1e-9)  # slope along d(30°)
    assert np.allclose(rotated(z, 1.0, 0.0), z)


# --- the Gwyddion Simple Field -----------------------------------------------------------------


def parse_gsf(data: bytes):
    """An independent reader of what Gwyddion expects (gwyddion.net user guide, 'Simple Field
    Files'): magic line, 'name = value' lines, 1–4 NULs to a multiple of 4, LE float32."""
    assert data.startswith(b"Gwyddion Simple Field 1.0\n")
    end = data.index(b"\0")
    start = end + (4 - end % 4)
    assert 1 <= start - end <= 4 and start % 4 == 0
    assert set(data[end:start]) == {0}
    head = {}
    for line in data[len(b"Gwyddion Simple Field 1.0\n") : end].decode().splitlines():
        k, v = line.split("=", 1)
        head[k.strip()] = v.strip()
    nx, ny = int(head["XRes"]), int(head["YRes"])
    assert len(data) == start + 4 * nx * ny
    z = np.array(struct.unpack(f"<{nx * ny}f", data[start:])).reshape(ny, nx)
    return head, z


@pytest.mark.parametrize("shape", [(3, 5), (64, 48), (1, 1)])
def test_gsf_round_trips_bit_exactly_with_the_header_gwyddion_expects(tmp_path, shape):
    rng = np.random.default_rng(1)
    z = rng.normal(0, 3e-8, shape).astype(np.float32)
    path = tmp_path / "h.gsf"
    write_gsf(path, z, 39e-9, xy_unit="m", z_unit="m", title="t µm")  # non-ASCII title
    head, got = parse_gsf(path.read_bytes())
    assert head["XRes"] == str(shape[1]) and head["YRes"] == str(shape[0])
    assert float(head["XReal"]) == shape[1] * 39e-9 and float(head["YReal"]) == shape[0] * 39e-9
    assert head["XYUnits"] == "m" and head["ZUnits"] == "m" and head["Title"] == "t µm"
    assert np.array_equal(got, z.astype(float))
    back = read_gsf(path)
    assert back.z.dtype == np.float32 and back.z.tobytes() == z.tobytes()
    assert back.dx == 39e-9 and back.xy_unit == "m" and back.z_unit == "m"


def test_gsf_padding_covers_every_remainder():
    for k in range(8):
        data = gsf_bytes(np.zeros((2, 2)), 1.0, title="x" * k)
        head, _ = parse_gsf(data)
        assert head["Title"] == "x" * k if k else "Title" not in head


def test_gsf_bad_files_are_one_line_and_sizes_are_checked_first(tmp_path):
    p = tmp_path / "h.gsf"
    p.write_bytes(b"not a gsf\n\0\0")
    one_line("no 'Gwyddion Simple Field 1.0' magic line", read_gsf, p)
    # a header that claims 100000 × 100000 pixels: refused from the header, nothing allocated
    p.write_bytes(MAGIC + b"XRes = 100000\nYRes = 100000\n\0\0")
    one_line(r"100000 × 100000 = 10,000,000,000 pixels, more than", read_gsf, p)
    good = gsf_bytes(np.ones((4, 4)), 0.5)
    p.write_bytes(good[:-3])
    one_line(r"bytes, but its header \(4 × 4 float32\) needs", read_gsf, p)
    p.write_bytes(good.replace(b"XRes = 4", b"XRes = four"))
    one_line("XRes = 'four' is not a number", read_gsf, p)
    p.write_bytes(MAGIC + b"XRes = 1\n")
    one_line("no NUL ends the GSF header", read_gsf, p)
    one_line("line break", gsf_bytes, np.ones((2, 2)), 1.0, title="a\nb")
    one_line("not finite", gsf_bytes, np.array([[np.nan, 1.0]]), 1.0)


def test_forward3d_reads_a_gsf_height_map(tmp_path):
    rng = np.random.default_rng(5)
    z = (rng.normal(0, 0.3, (24, 24))).astype(np.float32).astype(float)
    p = tmp_path / "h.gsf"
    write_gsf(p, z, 0.5, xy_unit="m", z_unit="m")
    hf = load_heightfield(p)
    assert hf.dx == 0.5 and hf.dy == 0.5 and np.array_equal(hf.z, z)
    np.save(tmp_path / "h.npy", z)
    ref = load_heightfield(tmp_path / "h.npy", spacing=0.5)
    assert np.array_equal(visible_measure3d(hf, 90.0, 4.0), visible_measure3d(ref, 90.0, 4.0))
    write_gsf(p, z, 0.5, xy_unit="m", z_unit="nm")
    one_line(r"lateral unit 'm' and height unit 'nm' differ", load_heightfield, p)
    write_gsf(p, z, 0.5)
    one_line(r"--spacing 2 disagrees", load_heightfield, p, 2.0)
    # larger than forward3d's MAX_NODES: refused from the header
    p.write_bytes(MAGIC + b"XRes = 1000\nYRes = 1000\n\0\0")
    one_line("pixels, more than 262,144", load_heightfield, p)


def test_realise_planes_structure_files(tmp_path):
    rng = np.random.default_rng(8)
    ests = [section_estimate(heavy_profile(rng, 0.15)) for _ in range(3)]
    planes = PlaneEstimates.from_estimates([80.0, 90.0, 100.0], ests, 1.0)
    s = realise_planes(planes, nodes=64)
    s.to_ply(tmp_path / "s.ply")
    from estimation.structure3d import read_ply

    mesh = read_ply(tmp_path / "s.ply")
    assert len(mesh.vertices) == 64 * 64 and len(mesh.faces) == 2 * 63 * 63
    assert np.all(mesh.normals[:, 2] > 0)
    head, z = parse_gsf(s.gsf_bytes(width=10e-6, unit="m"))
    assert head["XYUnits"] == head["ZUnits"] == "m"
    assert float(head["XReal"]) == pytest.approx(64 * 10e-6 / 63)
    # x, y and z scaled together: the slopes stay
    assert np.allclose(z, (s.z * 10e-6).astype(np.float32), rtol=1e-6, atol=0)
    rep = s.report()
    assert rep["kind"] == "height_field" and len(rep["realisation"]["planes"]) == 3
