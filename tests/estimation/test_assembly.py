"""Assembly of cross-sections into a 3-D structure (paper §3.6): the theta test, registration,
the paper's rotated structure (figs. 9–11), the loft, PLY/STL/arrays files, bad input."""

from dataclasses import replace

import h5py
import numpy as np
import pytest

from estimation.assembly import (
    PlaneEstimates,
    PlaneOptions,
    assemble,
    compare_planes,
    estimate_planes,
    match_points,
    plane_grids,
    reproduction,
)
from estimation.csvio import BrdfTable
from estimation.errors import InputError
from estimation.forward import visible_measure
from estimation.grid import grid_angles
from estimation.profile import Profile
from estimation.structure3d import (
    PlaneSection,
    Structure3D,
    height_field_mesh,
    section_points,
)

STEP = 2.0
# a 5-facet section the estimator recovers exactly (normals at bin centres of the 2° grid)
ALPHA = [69.0, 20.0, 94.0, 107.0, 25.0]
LENGTH = [0.644, 0.744, 0.857, 0.561, 1.37]


def section(alpha=ALPHA, length=LENGTH, start=(0.0, 0.0)) -> Profile:
    a = np.radians(alpha)
    w = np.stack([np.multiply(length, np.sin(a)), -np.multiply(length, np.cos(a))], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)]) + np.asarray(start)
    return Profile(v[:, 0], v[:, 1])


def table(grids, thetas, step=STEP, drop=None) -> BrdfTable:
    """A multi-plane BrdfTable (every grid pair a row; ``drop``: (plane, i, j) rows left out)."""
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    rows = [[], [], [], []]
    for k, (V, t) in enumerate(zip(grids, thetas, strict=True)):
        keep = np.ones(V.shape, bool)
        if drop is not None and drop[0] == k:
            keep[drop[1], drop[2]] = False
        for r, a in zip(rows, (pi[keep], pr[keep], V[keep], np.full(keep.sum(), t)), strict=True):
            r.append(a)
    return BrdfTable(*(np.concatenate(r) for r in rows), step_deg=step)


# --- independent readers (not the module's): what MeshLab/ParaView parse ---------------------


def parse_ply(path):
    lines = path.read_text().splitlines()
    assert lines[0] == "ply" and lines[1] == "format ascii 1.0"
    end = lines.index("end_header")
    header = lines[:end]
    nv = int(next(x for x in header if x.startswith("element vertex")).split()[2])
    nf = int(next(x for x in header if x.startswith("element face")).split()[2])
    props = [x.split()[2] for x in header if x.startswith("property double")]
    assert props == ["x", "y", "z"]
    assert "property list uchar int vertex_indices" in header
    body = lines[end + 1 :]
    assert len(body) == nv + nf
    v = np.array([[float(c) for c in x.split()] for x in body[:nv]])
    f = np.array([[int(c) for c in x.split()] for x in body[nv:]])
    assert (f[:, 0] == 3).all()
    return v, f[:, 1:]


def parse_stl_binary(path):
    data = path.read_bytes()
    assert not data[:5] == b"solid"  # a binary STL must not look like an ASCII one
    n = int.from_bytes(data[80:84], "little")
    assert len(data) == 84 + 50 * n
    out = np.empty((n, 12), np.float32)
    for k in range(n):  # 50-byte records: 12 float32 + uint16, not aligned for a view
        out[k] = np.frombuffer(data, "<f4", 12, 84 + 50 * k)
    return out[:, 3:].reshape(n, 3, 3).astype(float), out[:, :3].astype(float)


def parse_stl_ascii(path):
    words = path.read_text().split()
    assert words[0] == "solid" and "endsolid" in words
    tris, norms = [], []
    k = 0
    while k < len(words):
        if words[k] == "facet":
            assert words[k + 1] == "normal"
            norms.append([float(w) for w in words[k + 2 : k + 5]])
            k += 5
            assert words[k : k + 2] == ["outer", "loop"]
            k += 2
            tri = []
            for _ in range(3):
                assert words[k] == "vertex"
                tri.append([float(w) for w in words[k + 1 : k + 4]])
                k += 4
            assert words[k : k + 2] == ["endloop", "endfacet"]
            tris.append(tri)
        k += 1
    return np.array(tris), np.array(norms)


# --- the theta test ---------------------------------------------------------------------------


def test_unchanged_with_theta_is_decided_against_the_noise():
    rng = np.random.default_rng(7)
    V = visible_measure(section(), STEP)
    sigma = 2e-3 * V.max()
    noisy = np.stack([V + rng.normal(0, sigma, V.shape) for _ in range(4)])
    assert not np.array_equal(noisy[0], noisy[1])  # not exact equality
    noise = [(sigma, 0.0)] * 4
    same = compare_planes(noisy, noise, 0.01, [30, 60, 90, 120])
    assert same.unchanged is True
    assert 0.9 < same.chi2 / same.dof < 1.1  # χ² ≈ dof for pure noise
    assert same.p_value > 0.01
    assert "does not change" in same.message
    # a real change of a few σ at a small fraction of the samples is detected
    other = visible_measure(section(length=[0.644, 0.744, 0.857, 0.561, 1.40]), STEP)
    assert 0 < np.abs(other - V).max() < 0.05 * V.max()
    changed = noisy.copy()
    changed[2] = other + rng.normal(0, sigma, V.shape)
    diff = compare_planes(changed, noise, 0.01, [30, 60, 90, 120])
    assert diff.unchanged is False and diff.p_value < 1e-6
    assert max(diff.plane_reduced_chi2, key=diff.plane_reduced_chi2.get) == 90.0
    assert "theta=90" in diff.message
    # the same change hidden in noise 30× larger is not significant
    big = [(30 * sigma, 0.0)] * 4
    scaled = np.stack([V + rng.normal(0, 30 * sigma, V.shape) for _ in range(4)])
    scaled[2] = other + rng.normal(0, 30 * sigma, V.shape)
    assert compare_planes(scaled, big, 0.01).unchanged is True


def test_unchanged_brdf_shares_one_cross_section():
    rng = np.random.default_rng(3)
    p = section()
    V = visible_measure(p, STEP)
    sigma = 1e-3 * V.max()
    grids = [V + rng.normal(0, sigma, V.shape) for _ in range(3)]
    pe = estimate_planes(table(grids, [45.0, 90.0, 135.0]))
    assert pe.theta_test.unchanged is True and pe.shared
    assert pe.estimates[0] is pe.estimates[1] is pe.estimates[2]
    # the noise the test used was estimated from the data, not given
    assert all(0.3 * sigma < a < 3 * sigma for a, _ in pe.theta_test.noise.values())
    s = assemble(pe)
    assert [x.method for x in s.sections] == ["shared"] * 3
    got = s.sections[0].profile
    assert got.n_facets == p.n_facets
    assert np.allclose(got.x - got.x[0], p.x, atol=0.02) and np.allclose(
        got.z - got.z[0], p.z, atol=0.02
    )
    assert pe.report()["theta_test"]["unchanged"] is True


# --- the paper's rotated structure (figs. 9–11) -----------------------------------------------


def test_paper_rotated_structure():
    truth = section()
    radius = 1.0 - truth.z.min()  # t = z + radius ≥ 1: a surface of revolution about x
    thetas = np.arange(1, 11) * 16.0  # 16°, 32°, … 160°
    V = visible_measure(truth, STEP)  # by construction each plane's V is the profile's V
    opts = PlaneOptions(estimate_every_plane=True)
    pe = estimate_planes(table([V] * thetas.size, thetas), opts)
    assert pe.theta_test.unchanged is True and not pe.shared
    assert pe.theta_test.chi2 / pe.theta_test.dof < 1e-9  # equal up to float rounding
    for e in pe.estimates:
        assert e.residual_max < 1e-9 * V.max()
        assert len(e.occluders_abs) >= 2

    # the occluders of one section coincide with vertices of every other section (the ones on
    # the section: the estimator also reports an "either" occluder of a 3-line run on face
    # 107° whose readings are both off the profile; it coincides with the other planes' too)
    def off(points, prof):
        verts = prof if isinstance(prof, np.ndarray) else np.stack([prof.x, prof.z], 1)
        return np.linalg.norm(points[:, None] - verts[None], axis=2).min(axis=1)

    for e in pe.estimates:
        real = e.occluders_abs[off(e.occluders_abs, e.profile) < 1e-9]
        assert len(real) >= 3
        for o in pe.estimates:
            assert off(real, o.profile).max() < 1e-9
            assert off(e.occluders_abs, o.occluders_abs).max() < 1e-9
    s = assemble(pe, base=1.0)
    assert len(s.sections) == thetas.size
    assert all(x.method in ("reference", "occluders") for x in s.sections)
    assert np.nanmax([x.residual for x in s.sections]) < 1e-9
    assert all(x.matched >= 2 for x in s.sections)
    # the assembled structure reproduces every plane's BRDF
    for row in reproduction(s, pe):
        assert row["relative"] < 1e-9 and row["loft_relative"] < 1e-9
    # and it is the rotated section itself
    ref = Structure3D.revolved(truth.translated(0.0, radius), thetas)
    assert s.mesh.vertices.shape == ref.mesh.vertices.shape
    assert np.allclose(s.mesh.vertices, ref.mesh.vertices, atol=1e-6)
    assert len(s.mesh.faces) == 2 * (thetas.size - 1) * (s.x_grid.size - 1)


def test_paper_rotated_structure_with_noise():
    truth = section()
    rng = np.random.default_rng(4)
    V = visible_measure(truth, STEP)
    sigma = 1e-3 * V.max()
    thetas = [30.0, 70.0, 110.0, 150.0]
    grids = [V + rng.normal(0, sigma, V.shape) for _ in thetas]
    pe = estimate_planes(table(grids, thetas), PlaneOptions(estimate_every_plane=True))
    assert pe.theta_test.unchanged is True
    s = assemble(pe, base=1.0)
    assert all(x.method in ("reference", "occluders") for x in s.sections)
    resid = np.array([x.residual for x in s.sections])
    # the occluders of the planes agree within their noise: RMS distance from the common ones
    # under 2 % of the width (measured 0.4–1.3 %)
    assert np.all(resid < 0.02 * truth.width)
    assert np.all(resid > 0)  # … and do not coincide exactly
    for row in reproduction(s, pe):
        assert row["section_rms"] < 1.5 * sigma  # every plane's V within its noise
    for x in s.sections:  # each placed section is the true one (up to its x origin)
        p = x.profile
        assert p.n_facets == truth.n_facets
        assert np.allclose(p.x - p.x[0], truth.x, atol=0.03)
        assert np.allclose(p.z - p.z.min(), truth.z - truth.z.min(), atol=0.03)


# --- registration -----------------------------------------------------------------------------


def prefixed(ell, alpha=60.0) -> Profile:
    """The section behind a leading facet of length ell: its vertices move by ell·e(alpha)."""
    return section(alpha=[alpha, *ALPHA], length=[ell, *LENGTH])


def test_registration_finds_each_planes_offset():
    ells = [0.6, 0.7, 0.8, 0.9, 1.0]
    thetas = [30.0, 60.0, 90.0, 120.0, 150.0]
    grids = [visible_measure(prefixed(ell), STEP) for ell in ells]
    pe = estimate_planes(table(grids, thetas))
    assert pe.theta_test.unchanged is False and not pe.shared
    s = assemble(pe)
    e60 = np.array([np.sin(np.radians(60.0)), -np.cos(np.radians(60.0))])
    ref = next(x for x in s.sections if x.method == "reference")
    k_ref = thetas.index(ref.theta_deg)
    for x, ell in zip(s.sections, ells, strict=True):
        # the common part (after the leading facet) lands in one place in every plane
        expected = -(ell - ells[k_ref]) * e60
        assert np.allclose(x.offset, expected, atol=1e-7), (x.theta_deg, x.offset, expected)
        assert x.residual < 1e-7 and x.matched >= 2
    cores = [np.stack([x.profile.x[1:], x.profile.z[1:]], 1) for x in s.sections]
    for c in cores[1:]:
        assert np.allclose(c, cores[0], atol=1e-7)
    rows = reproduction(s, pe)
    assert max(r["relative"] for r in rows) < 1e-9
    # the loft spans the x range all sections share (each starts at its own leading vertex)
    assert s.x_grid[0] == pytest.approx(max(x.profile.x[0] for x in s.sections))


def test_registration_is_robust_to_outliers_and_shifts():
    V = visible_measure(section(), STEP)
    pe = estimate_planes(table([V, V], [40.0, 80.0]))
    base = pe.estimates[0]
    rng = np.random.default_rng(5)
    thetas = [20.0, 50.0, 80.0, 110.0, 140.0, 170.0]
    shifts = rng.uniform(-3, 3, (len(thetas), 2))
    ests = []
    for d in shifts:
        junk = rng.uniform(-2, 6, (2, 2))  # spurious occluders, different in every plane
        occ = np.vstack([base.occluders_abs + d, junk])
        prof = base.profile.translated(*d)
        ests.append(replace(base, profile=prof, occluders_abs=occ[rng.permutation(len(occ))]))
    planes = PlaneEstimates.from_estimates(thetas, ests, STEP)
    s = assemble(planes)
    ref = next(k for k, x in enumerate(s.sections) if x.method == "reference")
    for k, x in enumerate(s.sections):
        assert np.allclose(x.offset, shifts[ref] - shifts[k], atol=1e-9)
        assert x.residual < 1e-9
    verts = [np.stack([x.profile.x, x.profile.z], 1) for x in s.sections]
    assert all(np.allclose(v, verts[0], atol=1e-9) for v in verts)


def test_match_points_least_squares_and_noise():
    rng = np.random.default_rng(2)
    B = rng.uniform(0, 5, (8, 2))
    d = np.array([0.7, -1.3])
    noise = rng.normal(0, 1e-3, B.shape)
    A = np.vstack([B[:6] - d + noise[:6], [[9.0, 9.0], [-4.0, 2.0]]])  # 6 true, 2 outliers
    m = match_points(A, B, tol=5e-3)
    assert len(m.pairs) == 6 and all(i < 6 and i == j for i, j in m.pairs)
    assert np.allclose(m.offset, d - noise[:6].mean(0), atol=1e-12)  # the least-squares offset
    assert m.rms < 3e-3 and not m.ambiguous


def test_fallback_to_vertices_and_unregistered_planes():
    V = visible_measure(section(), STEP)
    e = estimate_planes(table([V, V], [40.0, 80.0])).estimates[0]
    # the same section far away, with no occluders: registered on its vertices
    moved = replace(e, profile=e.profile.translated(100.0, 5.0), occluders_abs=np.zeros((0, 2)))
    s = assemble(PlaneEstimates.from_estimates([40.0, 80.0, 120.0], [e, replace(e), moved], STEP))
    got = {x.theta_deg: x for x in s.sections}
    assert got[120.0].method == "vertices"
    assert np.allclose(got[120.0].offset - got[40.0].offset, [-100.0, -5.0], atol=1e-9)
    assert any("theta=120: too few common occluding vertices" in n for n in s.notes)
    # another shape far away shares nothing: left where it is, and then nothing to loft
    other = section(alpha=[150.0, 40.0, 120.0], length=[1.0, 0.5, 0.8], start=(100.0, 0.0))
    lone = replace(e, profile=other, occluders_abs=np.zeros((0, 2)))
    planes = PlaneEstimates.from_estimates([40.0, 80.0, 120.0], [e, replace(e), lone], STEP)
    raises_one_line(r"theta=120 .*unregistered", assemble, planes)


# --- the structure, the loft and the files ----------------------------------------------------


def small_structure():
    p = section().translated(0.0, 2.0)
    return p, Structure3D.revolved(p, [30.0, 60.0, 90.0, 120.0])


def test_loft_points_and_orientation():
    p, s = small_structure()
    n = s.x_grid.size
    assert np.array_equal(s.x_grid, p.x)  # one section: the grid is its vertices
    assert s.mesh.vertices.shape == (4 * n, 3)
    assert len(s.mesh.faces) == 2 * 3 * (n - 1)
    for k, th in enumerate(s.thetas_deg):
        v = s.mesh.vertices[k * n : (k + 1) * n]
        assert np.allclose(v, section_points(p.x, p.z, th))
        assert np.allclose(np.hypot(v[:, 1], v[:, 2]), p.z)  # t is the distance from the axis
    # the normals point along the section's upward normal: away from the axis for t > 0
    tri = s.mesh.triangles
    centre = tri.mean(axis=1)
    radial = centre * np.array([0.0, 1.0, 1.0])
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    nrm = s.mesh.normals
    # each triangle's normal, projected on (x, radial), is the facet normal (−dz, dx)/L
    ax = nrm[:, 0]
    ar = np.sum(nrm * radial, axis=1)
    facet = np.searchsorted(p.x, centre[:, 0]) - 1
    expected = p.normals[facet]
    assert np.all(ar > 0)
    assert np.allclose(ax, expected[:, 0], atol=0.2) and np.allclose(ar, expected[:, 1], atol=0.2)


def test_ply_round_trip(tmp_path):
    _, s = small_structure()
    path = tmp_path / "s.ply"
    s.to_ply(path)
    v, f = parse_ply(path)
    assert v.shape == s.mesh.vertices.shape and f.shape == s.mesh.faces.shape
    assert np.array_equal(v, s.mesh.vertices)  # %.17g: exact
    assert np.array_equal(f, s.mesh.faces)


@pytest.mark.parametrize("binary", [True, False])
def test_stl_round_trip(tmp_path, binary):
    _, s = small_structure()
    path = tmp_path / "s.stl"
    s.to_stl(path, binary=binary)
    tri, nrm = (parse_stl_binary if binary else parse_stl_ascii)(path)
    assert tri.shape == (len(s.mesh.faces), 3, 3)
    assert np.allclose(tri, s.mesh.triangles, rtol=1e-6, atol=1e-6)
    assert np.allclose(nrm, s.mesh.normals, atol=1e-6)
    if binary:
        assert path.stat().st_size == 84 + 50 * len(s.mesh.faces)


def test_arrays_round_trip_through_hdf5(tmp_path):
    V = visible_measure(section(), STEP)
    pe = estimate_planes(
        table([V, V, V], [40.0, 80.0, 120.0]), PlaneOptions(estimate_every_plane=True)
    )
    s = assemble(pe)
    arrays = s.to_arrays()
    assert all(isinstance(a, np.ndarray) for a in arrays.values())
    with h5py.File(tmp_path / "s.h5", "w") as fh:
        g = fh.create_group("structure3d")
        for k, a in arrays.items():
            g.create_dataset(k, data=a)
    with h5py.File(tmp_path / "s.h5", "r") as fh:
        back = Structure3D.from_arrays(fh["structure3d"])
    assert [x.method for x in back.sections] == [x.method for x in s.sections]
    assert np.array_equal(back.mesh.vertices, s.mesh.vertices)
    assert np.array_equal(back.mesh.faces, s.mesh.faces)
    for a, b in zip(back.sections, s.sections, strict=True):
        assert a.theta_deg == b.theta_deg and np.array_equal(a.profile.x, b.profile.x)
        assert np.array_equal(a.offset, b.offset) and np.array_equal(a.occluders, b.occluders)
    assert back.notes == s.notes


def test_height_field_mesh():
    z = np.arange(12.0).reshape(3, 4) ** 0.5
    m = height_field_mesh(z, x=[0, 0.5, 1.0, 1.5], y=[0, 2, 4])
    assert m.vertices.shape == (12, 3) and m.faces.shape == (2 * 2 * 3, 3)
    assert m.area == pytest.approx(
        sum(0.5 * np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0])) for t in m.triangles)
    )
    assert np.all(m.normals[:, 2] > 0)  # wound upward
    assert np.allclose(m.vertices[5], [0.5, 2.0, z[1, 1]])


# --- bad input --------------------------------------------------------------------------------


def raises_one_line(match, fn, *args, **kw):
    with pytest.raises(InputError, match=match) as info:
        fn(*args, **kw)
    assert "\n" not in str(info.value)


def test_bad_input_one_line_messages():
    V = visible_measure(section(), STEP)
    with pytest.raises(InputError, match=r"plane theta=80 has another grid than plane theta=40"):
        plane_grids(table([V, V], [40.0, 80.0], drop=(1, 10, 20)))
    off = table([V], [40.0])
    off = BrdfTable(off.phi_i + 0.5, off.phi_r, off.value, off.theta, STEP)
    with pytest.raises(InputError, match="not on the 2° grid"):
        plane_grids(off)
    single = estimate_planes(table([V], [40.0]))
    assert single.theta_test.unchanged is None
    with pytest.raises(InputError, match="at least two planes; got 1 \\(theta=40\\)"):
        assemble(single)
    e = single.estimates[0]
    with pytest.raises(InputError, match="are one plane"):
        PlaneEstimates.from_estimates([40.0, 40.0 + 1e-8], [e, e], STEP)
    with pytest.raises(InputError, match="row 1, column 2 is not finite"):
        height_field_mesh(np.array([[0.0, 1.0, 2.0], [0.0, 1.0, np.nan]]))
    with pytest.raises(InputError, match="x grid is not uniform"):
        height_field_mesh(np.zeros((2, 3)), x=[0.0, 1.0, 2.5])
    with pytest.raises(InputError, match="two sections in the same plane"):
        Structure3D.from_sections([PlaneSection(40.0, e.profile), PlaneSection(40.0, e.profile)])


def test_from_estimates_runs_the_theta_test_on_given_grids():
    rng = np.random.default_rng(8)
    V = visible_measure(section(), STEP)
    sigma = 1e-3 * V.max()
    grids = np.stack([V + rng.normal(0, sigma, V.shape) for _ in range(3)])
    e = estimate_planes(table([V, V], [40.0, 80.0])).estimates[0]
    planes = PlaneEstimates.from_estimates([120.0, 40.0, 80.0], [e, e, e], STEP, grids=grids)
    assert planes.thetas.tolist() == [40.0, 80.0, 120.0]
    assert planes.theta_test.unchanged is True
    assert 0.9 < planes.theta_test.chi2 / planes.theta_test.dof < 1.1
