"""Order-fixed linear algebra (estimation.linalg, estimation.lsq) against LAPACK/scipy
references and analytic cases; and its one promise: the bits depend on the input alone."""

import numpy as np
import pytest
from scipy.optimize import least_squares, nnls

from estimation import linalg
from estimation.lsq import least_squares_box

RNG = np.random.default_rng(12)


def test_dot_and_norm_are_compensated():
    # 1 + 1e-16 × 1e4 − 1: a plain left-to-right sum loses every small term
    a = np.concatenate([[1.0], np.full(10_000, 1e-16), [-1.0]])
    assert linalg.dot(a, np.ones_like(a)) == pytest.approx(1e-12, rel=1e-6)
    x = RNG.standard_normal(5000)
    assert linalg.norm(x) == pytest.approx(np.linalg.norm(x), rel=1e-14)
    assert linalg.norm(np.array([1e300, 1e300])) == pytest.approx(np.sqrt(2) * 1e300)
    assert linalg.norm(np.zeros(3)) == 0.0


def test_products_match_blas():
    A, B = RNG.standard_normal((37, 11)), RNG.standard_normal((11, 5))
    np.testing.assert_allclose(linalg.matmul(A, B), A @ B, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(linalg.matmul(A, B[:, 0]), A @ B[:, 0], rtol=1e-13, atol=1e-13)
    G = linalg.gram(A)
    np.testing.assert_allclose(G, A.T @ A, rtol=1e-13, atol=1e-12)
    assert np.array_equal(G, G.T)  # symmetric exactly
    ints = (np.arange(16)[:, None] >> np.arange(4)[None, :]) & 1  # the join's bit masks
    np.testing.assert_allclose(linalg.matmul(ints, B[:4]), ints @ B[:4], rtol=1e-13)


def test_least_squares_full_rank_and_deficient():
    A, b = RNG.standard_normal((50, 6)), RNG.standard_normal(50)
    x, rank = linalg.lstsq(A, b)
    assert rank == 6
    np.testing.assert_allclose(x, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-10, atol=1e-12)
    D = np.column_stack([A[:, :3], A[:, 0] - 2 * A[:, 1]])  # a dependent column
    x, rank = linalg.lstsq(D, b)
    assert rank == 3
    best = np.linalg.lstsq(D, b, rcond=None)[0]
    assert np.linalg.norm(D @ x - b) == pytest.approx(np.linalg.norm(D @ best - b), rel=1e-12)


def test_cholesky_and_two_by_two():
    M = RNG.standard_normal((8, 8))
    S = M @ M.T + 8 * np.eye(8)
    g = RNG.standard_normal(8)
    np.testing.assert_allclose(linalg.solve_spd(S, g), np.linalg.solve(S, g), rtol=1e-12)
    assert linalg.solve_spd(-S, g) is None
    np.testing.assert_allclose(linalg.solve2([[2.0, 1.0], [1.0, 3.0]], [3.0, 5.0]), [0.8, 1.4])
    assert linalg.solve2([[1.0, 2.0], [2.0, 4.0]], [1.0, 1.0]) is None


def test_eigen_pseudo_inverse_and_singular_values():
    M = RNG.standard_normal((20, 7))
    S = M.T @ M
    w, V = linalg.eigh(S)
    np.testing.assert_allclose(w, np.linalg.eigvalsh(S), rtol=1e-11)
    np.testing.assert_allclose(V @ np.diag(w) @ V.T, S, atol=1e-10)
    R = np.column_stack([M[:, :4], M[:, :3].sum(axis=1)])  # rank 4 of 5
    Sr = R.T @ R
    np.testing.assert_allclose(linalg.pinv_sym(Sr, 1e-12), np.linalg.pinv(Sr, 1e-12), atol=1e-9)
    s, vt = linalg.singular(R)
    np.testing.assert_allclose(s, np.linalg.svd(R, compute_uv=False), rtol=1e-10, atol=1e-12)
    assert np.linalg.norm(R @ vt[-1]) < 1e-12  # the null vector
    assert abs(np.linalg.norm(vt[-1]) - 1.0) < 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_nnls_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    A = np.abs(rng.standard_normal((40, 12))) + 0.1 * rng.standard_normal((40, 12))
    b = rng.standard_normal(40) + 0.5
    x, r = linalg.nnls(A, b)
    xs, rs = nnls(A, b)
    assert np.all(x >= 0)
    assert r == pytest.approx(rs, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(x, xs, atol=1e-9)


def test_bounded_least_squares_rosenbrock_on_a_box():
    """An analytic case: Rosenbrock with the third variable's optimum (3) outside its box
    (≤ 2.5): the fit ends on the bound, as scipy's does."""

    def f(q):
        return np.array([10 * (q[1] - q[0] ** 2), 1 - q[0], 0.1 * (q[2] - 3.0)])

    lo, hi = np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 2.5])
    got = least_squares_box(f, np.array([-1.2, 1.0, 0.0]), lo, hi, np.full(3, 1e-7), 200,
                            1e-15, 1e-15, 1e-15)  # fmt: skip
    ref = least_squares(f, [-1.2, 1.0, 0.0], bounds=(lo, hi)).x
    np.testing.assert_allclose(got.x, ref, atol=1e-6)
    np.testing.assert_allclose(got.x, [1.0, 1.0, 2.5], atol=1e-6)
    assert got.success and got.jac.shape == (3, 3)


def test_bounded_least_squares_fits_an_exponential():
    t = np.linspace(0, 4, 60)
    y = 2.5 * np.exp(-1.3 * t) + 0.2

    def f(q):
        return q[0] * np.exp(-q[1] * t) + q[2] - y

    got = least_squares_box(f, np.array([1.0, 0.5, 0.0]), np.full(3, -10.0), np.full(3, 10.0),
                            np.full(3, 1e-8), 100, 1e-15, 1e-15, 1e-15)  # fmt: skip
    np.testing.assert_allclose(got.x, [2.5, 1.3, 0.2], rtol=1e-6)


def test_results_depend_on_the_values_alone():
    """The same values in another memory layout (a strided view, Fortran order, another
    address) give the same bits: nothing depends on alignment or on how the array was made."""
    A = RNG.standard_normal((300, 9))
    b = RNG.standard_normal(300)
    big = np.zeros((600, 20))
    big[::2, 3:12] = A
    views = [A, np.asfortranarray(A), big[::2, 3:12], A.copy()]
    xs = [linalg.lstsq(v, b)[0] for v in views]
    gs = [linalg.gram(v) for v in views]
    for x, g in zip(xs[1:], gs[1:], strict=True):
        assert np.array_equal(x, xs[0]) and np.array_equal(g, gs[0])
    assert linalg.dot(b[1:], b[1:]) == linalg.dot(np.ascontiguousarray(b[1:]), b[1:].copy())
