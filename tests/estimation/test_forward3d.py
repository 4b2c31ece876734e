"""The 3-D forward model: extruded surfaces against the flatland model, closed forms, an
independent ray–triangle intersection test, reciprocity, non-extruded surfaces, bad input."""

import json

import numpy as np
import pytest

from app.cli import main
from estimation._kernels3d import ray_blocked, surface_z
from estimation.brdf import brdf_from_visible
from estimation.csvio import read_brdf
from estimation.forward import visible_measure
from estimation.forward3d import (
    HeightField,
    brdf3d,
    compare_cross_section,
    directions,
    triangles,
    visible_measure3d,
)
from estimation.grid import grid_angles
from estimation.profile import Profile


def centred_profile(rng, n, step, dx):
    """A profile whose facet normals sit at half-vector bin centres (unambiguous bins)."""
    alpha = rng.integers(20, 161, n) * (step / 2.0)  # h = m·s/2
    dz = -dx / np.tan(np.radians(alpha))
    return np.concatenate([[0.0], np.cumsum(dz)])


def test_extruded_profile_equals_flatland_in_plane_90():
    rng = np.random.default_rng(3)
    step, dx, dy = 2.0, 0.5, 0.7
    z = centred_profile(rng, 24, step, dx)
    hf = HeightField.extruded(z, 4, dx, dy)
    prof = Profile(np.arange(z.size) * dx, z)
    q = prof.alpha_deg / (step / 2.0)
    assert np.allclose(q, np.rint(q), atol=1e-9)  # at bin centres
    V = visible_measure(prof, step)
    V3 = visible_measure3d(hf, 90.0, step)
    assert V.max() > 0
    assert np.max(np.abs(V3 / hf.width_y - V)) <= 1e-7 * V.max()
    # f3 = f / T (T the out-of-plane acceptance)
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    for tilt in (step, 5.0):
        f = brdf_from_visible(V, pi, pr, step, prof.width, 1.5)
        f3 = brdf3d(hf, 90.0, step, tilt, n=1.5)
        assert np.allclose(f3, f / np.radians(tilt), rtol=1e-6, atol=1e-9 * f.max())


def test_flat_mirror():
    hf = HeightField(np.full((4, 5), 2.0), 0.5, 1.5)
    step = 3.0
    phi = grid_angles(step)
    V3 = visible_measure3d(hf, 90.0, step)
    i, j = np.nonzero(V3)
    assert np.all(phi[i] + phi[j] == 180.0) and i.size == phi.size
    assert np.allclose(V3[i, j], hf.area, rtol=1e-12)
    f3 = brdf3d(hf, 90.0, step)
    # an ideal mirror binned over the detector's solid angle s·T: f = 1 / (cos θ_r · s · T)
    expected = 1.0 / (np.sin(np.radians(phi[j])) * np.radians(step) ** 2)
    assert np.allclose(f3[i, j], expected, rtol=1e-12)
    # a tilted plane holds no specular pair: the mirror image of ω_i lies in plane 180 − θ
    assert np.all(visible_measure3d(hf, 70.0, step) == 0.0)


def test_extruded_v_groove_closed_form():
    # the flatland closed form of tests/test_forward.py, per unit length in y
    hf = HeightField.extruded([0.0, -1.0, 0.0], 3, 1.0, 0.8)
    step = 2.0
    V3 = visible_measure3d(hf, 90.0, step) / hf.width_y
    phi = grid_angles(step)

    def lit(a):
        return min(1.0, 2 * np.tan(np.radians(a)) / (1 + np.tan(np.radians(a))))

    checked = 0
    for i, pi in enumerate(phi):
        pr = 90.0 - pi
        if pr <= 0:
            continue
        j = int(round(pr / step)) - 1
        assert V3[i, j] == pytest.approx(np.sqrt(2) * min(lit(pi), lit(pr)), rel=1e-7, abs=1e-12)
        checked += 1
    assert checked == 44
    # its walls have normals in the xz plane: a tilted plane sees none of them
    assert np.all(visible_measure3d(hf, 60.0, step) == 0.0)


def _brute_blocked(hf, p, d, own):
    """Independent test: does the ray p + t·d (t > 0) cross any triangle but ``own``?
    Möller–Trumbore against every triangle of the grid (world coordinates)."""
    Z, dx, dy = hf.z, hf.dx, hf.dy
    ny, nx = Z.shape
    P = lambda i, j: np.array([i * dx, j * dy, Z[j, i]])  # noqa: E731
    k = 0
    for j in range(ny - 1):
        for i in range(nx - 1):
            lower = (P(i, j), P(i + 1, j), P(i + 1, j + 1))
            tris = (lower, (P(i, j), P(i + 1, j + 1), P(i, j + 1)))
            for a, b, c in tris:
                if k != own:
                    e1, e2 = b - a, c - a
                    h = np.cross(d, e2)
                    det = e1 @ h
                    if abs(det) > 1e-14:
                        s = p - a
                        u = (s @ h) / det
                        q = np.cross(s, e1)
                        v = (d @ q) / det
                        t = (e2 @ q) / det
                        if u >= 1e-9 and v >= 1e-9 and u + v <= 1 - 1e-9 and t > 1e-9:
                            return True
                k += 1
    return False


@pytest.mark.parametrize("theta", [90.0, 55.0, 130.0])
def test_ray_caster_against_brute_force_intersection(theta):
    rng = np.random.default_rng(int(theta))
    hf = HeightField(rng.normal(0.0, 0.6, (6, 7)), 0.9, 1.1)
    tri = triangles(hf)
    Z = np.ascontiguousarray(hf.z)
    agree = blocked = 0
    for _ in range(300):
        k = int(rng.integers(tri.ci.size))
        ci, cj, kind = int(tri.ci[k]), int(tri.cj[k]), int(tri.kind[k])
        a, b = sorted(rng.uniform(0.02, 0.98, 2))
        u, v = (b, a) if kind == 0 else (a, b)  # lower: u >= v, upper: u < v
        z = surface_z(Z, ci, cj, u, v)
        d = directions(theta, [rng.uniform(3.0, 177.0)])[0]
        if d @ tri.normal[k] <= 0:
            continue
        p = np.array([(ci + u) * hf.dx, (cj + v) * hf.dy, z])
        got = ray_blocked(Z, Z.max(), 1e-12, ci, cj, u, v, z, d[0] / hf.dx, d[1] / hf.dy, d[2])
        assert got == _brute_blocked(hf, p, d, k)
        agree += 1
        blocked += got
    assert agree > 100 and 10 < blocked < agree - 10  # both outcomes exercised


def random_field(n=24, seed=5):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.normal(0.0, 1.0, (n, n)), 2.0, mode="wrap")
    return HeightField(z * 0.5 / np.std(np.gradient(z)[0]))


@pytest.mark.parametrize("theta", [90.0, 60.0])
def test_reciprocity_and_bounds_on_a_random_field(theta):
    hf = random_field()
    V3 = visible_measure3d(hf, theta, 3.0)
    assert V3.max() > 0
    assert np.array_equal(V3, V3.T)
    assert (V3 >= 0).all() and np.isfinite(V3).all()


def test_no_sample_exceeds_the_area_of_its_bin():
    # V3 ≤ the area of the triangles in the bin (computed here independently), and shadowing
    # removes some of it
    hf = random_field(16, seed=9)
    step = 4.0
    V3 = visible_measure3d(hf, 90.0, step)
    tri = triangles(hf)
    alpha = np.degrees(np.arctan2(tri.normal[:, 2], tri.normal[:, 0]))
    m = np.floor(2 * alpha / step + 0.5 + 1e-9).astype(int)
    beta = np.arcsin(-tri.normal[:, 1] * 1.0)
    phi = grid_angles(step)
    total = 0.0
    for i in range(0, phi.size, 5):
        for j in range(phi.size):
            td = np.radians(phi[i] - phi[j]) / 2
            psi = np.arcsin(np.sin(2 * beta) * np.cos(td))
            inbin = (m == i + j + 2) & (psi >= -np.radians(step) / 2) & (psi < np.radians(step) / 2)
            assert V3[i, j] <= tri.area[inbin].sum() * (1 + 1e-12) + 1e-12
            total += tri.area[inbin].sum()
    assert 0.3 * total < V3[::5].sum() < 0.999 * total


def test_non_extruded_surfaces_and_their_report(tmp_path):
    n = 21
    x = np.arange(n, dtype=float)
    groove = np.clip(np.abs(x - 10.0) - 4.0, -4.0, 0.0) * 0.8  # a V-groove with flat shoulders
    crossed = np.minimum(groove[None, :], groove[:, None])  # one along y, one along x
    wave = 0.8 * np.abs(x % 8.0 - 4.0)  # a triangle wave of slope ±0.8
    egg = wave[None, :] + wave[:, None]  # an egg-crate: every wall tilted out of the xz plane
    ext = HeightField.extruded(groove, n)
    c_ext = compare_cross_section(ext, 2.0)
    assert c_ext.total_ratio == pytest.approx(1.0, abs=1e-7) and c_ext.rel_l1 < 1e-7
    c_cross = compare_cross_section(HeightField(crossed), 2.0)
    c_egg = compare_cross_section(HeightField(egg), 2.0)
    for c in (c_cross, c_egg):
        assert all(np.isfinite(v) for v in c.as_dict().values())
    # the crossed grooves differ from their rows' model where the grooves meet
    assert 0.01 < c_cross.rel_l1 < 1.0
    # the egg-crate's walls have n_y = ±0.53: none of them reflects in the xz plane, while
    # every row is a triangle wave to the cross-section model
    assert c_egg.total_ratio == 0.0 and c_egg.rel_l1 == pytest.approx(1.0)
    # through the command line, with the report
    path = tmp_path / "crossed.npz"
    np.savez(path, z=crossed * 0.5, x=x * 0.5, y=x * 0.5)  # the same shape at half the size
    out, rep = tmp_path / "v.csv", tmp_path / "r.json"
    args = ["forward3d", str(path), "--theta-deg", "90", "45", "--out", str(out)]
    assert main(args + ["--step-deg", "2", "--compare", str(rep)]) == 0
    table = read_brdf(out)
    assert list(table.planes) == [45.0, 90.0] and table.step_deg == 2.0
    hf = HeightField(crossed * 0.5, 0.5, 0.5)
    assert np.array_equal(table.plane(90.0).to_grid(), visible_measure3d(hf, 90.0, 2.0))
    report = json.loads(rep.read_text())
    assert report["planes"][0]["cross_section"]["rel_l1"] == pytest.approx(c_cross.rel_l1, rel=1e-6)
    assert report["planes"][1]["cross_section"] is None
    out2 = tmp_path / "f.csv"
    assert main(args[:5] + ["--out", str(out2), "--step-deg", "2", "--quantity", "brdf"]) == 0
    f3 = read_brdf(out2).plane(90.0).to_grid()
    assert np.allclose(f3, brdf3d(hf, 90.0, 2.0), rtol=1e-14, atol=0)


def _save(tmp_path, name, array):
    p = tmp_path / name
    np.save(p, array)
    return p


@pytest.mark.parametrize(
    "case, extra, needle",
    [
        ("nan", [], "not finite"),
        ("1d", [], "2-D"),
        ("3d", [], "2-D"),
        ("small", [], "too small"),
        ("nonuniform", [], "not uniform"),
        ("missing", [], "no such file"),
        ("text", [], "not a readable"),
        ("ok", ["--theta-deg", "0"], "outside 0..180"),
        ("ok", ["--theta-deg", "180"], "outside 0..180"),
        ("ok", ["--theta-deg", "-30"], "outside 0..180"),
        ("ok", ["--step-deg", "7"], "does not divide"),
        ("ok", ["--spacing", "0"], "--spacing"),
        ("conflict", ["--spacing", "2"], "disagrees"),
    ],
)
def test_bad_input_exit_status_2(tmp_path, capsys, case, extra, needle):
    z = np.zeros((5, 6))
    if case == "nan":
        z[2, 3] = np.nan
        path = _save(tmp_path, "h.npy", z)
    elif case == "1d":
        path = _save(tmp_path, "h.npy", np.zeros(8))
    elif case == "3d":
        path = _save(tmp_path, "h.npy", np.zeros((3, 3, 3)))
    elif case == "small":
        path = _save(tmp_path, "h.npy", np.zeros((1, 9)))
    elif case in ("nonuniform", "conflict"):
        path = tmp_path / "h.npz"
        x = np.array([0, 1, 2, 3.5, 4, 5.0]) if case == "nonuniform" else np.arange(6.0)
        np.savez(path, z=z, x=x, y=np.arange(5.0))
    elif case == "missing":
        path = tmp_path / "absent.npy"
    elif case == "text":
        path = tmp_path / "h.npy"
        path.write_text("not an array\n")
    else:
        path = _save(tmp_path, "h.npy", z)
    if "--theta-deg" not in extra:
        extra = ["--theta-deg", "90"] + extra
    assert main(["forward3d", str(path), "--out", str(tmp_path / "o.csv")] + extra) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err
    if case not in ("ok",) and "--" not in needle:
        assert str(path) in err
