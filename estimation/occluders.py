"""Step 2 of the estimator (paper §3.4): occluding vertices from grazing lines.

Frame: a main face of normal angle alpha and length L runs from its start vertex v_s to its end
vertex v_e = v_s + L·e with e = (sin alpha, −cos alpha) (docs/conventions.md §2).

Which end a shadow sits at (docs/estimator.md §2): light from phi < 90° comes from the right, so
the lit part of a face is [0, c] and the shadow, of length σ, touches the END vertex; from
phi > 90° the shadow touches the START vertex. The shadow boundary is then
B = v_e − σ·e (right) or B = v_s + σ·e (left), and the ray grazing the occluder passes through B
with direction d = (cos phi, sin phi): the paper's line L_n (eqs. 13–14, re-derived in our angles).

For an occluder q (relative to the anchor vertex) the perpendicular distance to line n is

    r_n = q_x sin phi_n − q_z cos phi_n ± σ_n cos(phi_n − alpha)     (+ right, − left)

so lines from one occluder are concurrent (r_n = 0): the successive intersections of the paper
(eqs. 15–16) coincide. We fit q by least squares over a run of lines, which is the paper's
cluster of intersections made robust to noise, and segment the lines (sorted by phi) into runs
that share one occluder; a change of occluder starts a new run. Runs need at least three lines
(two intersections, the paper's "two or more points", §3.4.3).

Which samples may be used (eq. 12 needs d_m(r, i) = 0 for the other direction): with both
directions on one side of the zenith, the lit intervals are anchored at the same end and the
intersection is the smaller one, so the shadow of the more grazing direction explains the whole
loss (d_m(r,i) − d_c = 0): those samples are always used. With the directions on opposite sides,
the two shadows sit at opposite ends and cannot be told apart from one number; such a sample is
not decided by its own line: a shadow at the end vertex cast from phi_a and one at the start vertex
cast from phi_b = 2h − phi_a are mirror images of each other across the face's perpendicular
bisector, so a run of such lines is concurrent under both readings — at q on the right and at its
mirror image on the left. Such runs become "either" occluders and the join decides which vertex
exists (eq. 12's condition d_m(r, i) = 0 then holds for the reading that the join confirms).
Fully lit (σ ≈ 0) and fully dark (σ ≈ L) samples carry no boundary and are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from estimation import linalg
from estimation.linalg import _qr_solve


@dataclass(frozen=True)
class GrazingLine:
    phi_deg: float  # the shadowing direction
    sigma: float  # shadow length on the face
    certain: bool  # same-side sample (True) or opposite-side candidate (False)


@dataclass
class Occluder:
    """An occluding vertex of a main face, relative to its anchor vertex (end for ``right``,
    start for ``left``), with the lines that fixed it and its fit quality."""

    side: str  # "right", "left", or "either" (an opposite-side run: q on the right or its mirror)
    rel: np.ndarray
    n_lines: int
    phi_range: tuple[float, float]
    rms: float
    std: float = 0.0
    intersections: list[tuple[float, float]] = field(default_factory=list)
    rel_alt: np.ndarray | None = None  # for "either": the mirror occluder, relative to the start


def line_rows(lines, alpha_deg: float, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Design matrix A and right side y with A @ q = y ⇔ all lines through q."""
    phi = np.radians([ln.phi_deg for ln in lines])
    sig = np.array([ln.sigma for ln in lines])
    a = np.radians(alpha_deg)
    A = np.stack([np.sin(phi), -np.cos(phi)], axis=1)
    sign = 1.0 if side == "right" else -1.0
    y = -sign * sig * np.cos(phi - a)
    return A, y


def fit_occluder(lines, alpha_deg: float, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares occluder position for a run of lines; returns (q, residuals)."""
    return _fit_rows(*line_rows(lines, alpha_deg, side))


def _fit_rows(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # the 2×2 normal equations in closed form (lstsq costs more than the fit for ~10 lines)
    # (order-fixed sums: estimation.linalg)
    a0, a1 = np.ascontiguousarray(A[:, 0]), np.ascontiguousarray(A[:, 1])
    a11, a12, a22 = linalg.dot(a0, a0), linalg.dot(a0, a1), linalg.dot(a1, a1)
    b1, b2 = linalg.dot(a0, y), linalg.dot(a1, y)
    det = a11 * a22 - a12 * a12
    if det > 1e-12 * max(a11 * a22, 1e-300):
        q = np.array([(a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det])
    else:
        q = linalg.lstsq(A, y)[0]
    return q, a0 * q[0] + a1 * q[1] - y


def successive_intersections(lines, alpha_deg: float, side: str) -> list[tuple[float, float]]:
    """The paper's eqs. 15–16: intersection of L_n and L_{n+1} (relative to the anchor)."""
    if len(lines) < 2:
        return []
    A, y = line_rows(lines, alpha_deg, side)
    # each pair's 2×2 system by Cramer's rule, all pairs at once
    a, b, c, d = A[:-1, 0], A[:-1, 1], A[1:, 0], A[1:, 1]
    det = a * d - b * c
    ok = np.abs(det) >= 1e-12
    x = (y[:-1] * d - b * y[1:])[ok] / det[ok]
    z = (a * y[1:] - c * y[:-1])[ok] / det[ok]
    return [(float(u), float(v)) for u, v in zip(x, z, strict=True)]


def refine_alpha(
    lines, side: str, alpha0_deg: float, half_width_deg: float, rtol: float | None = None
) -> float | None:
    """Joint fit of (q, alpha) to one concurrent run: the homogeneous system
    [sin φ, −cos φ, ±σ cos φ, ±σ sin φ] · [q_x, q_z, cos α, sin α] = 0 (null vector by SVD).
    Returns the refined alpha if it lies in the face's bin, else None. Needs >= 4 lines.
    ``rtol`` (exact data): also None unless the lines are concurrent at that alpha, the smallest
    singular value at most ``rtol`` of the largest."""
    if len(lines) < 4:
        return None
    phi = np.radians([ln.phi_deg for ln in lines])
    sig = np.array([ln.sigma for ln in lines])
    sign = 1.0 if side == "right" else -1.0
    M = np.stack([np.sin(phi), -np.cos(phi), sign * sig * np.cos(phi), sign * sig * np.sin(phi)], 1)
    scale = np.abs(M).max(axis=0)
    scale[scale == 0] = 1.0
    sv, vt = linalg.singular(M / scale)
    if sv[-2] < 1e-8 * sv[0]:
        return None  # the null space is not one-dimensional: alpha is not fixed by these lines
    if rtol is not None and sv[-1] > rtol * sv[0]:
        return None  # not one occluder at any normal: lines of different vertices
    v = vt[-1] / scale
    ca, sa = v[2], v[3]
    if np.hypot(ca, sa) == 0:
        return None
    alpha = np.degrees(np.arctan2(sa, ca)) % 360.0
    if alpha > 180:
        alpha -= 180.0  # the null vector's sign is arbitrary
    if abs(alpha - alpha0_deg) <= half_width_deg * 1.05:
        return float(alpha)
    return None


def segment_runs(lines, alpha_deg: float, side: str, tol: float, min_lines: int = 3):
    """Split lines (sorted by phi) into maximal runs through one occluder (residual <= tol).

    Greedy: grow a run while the least-squares occluder keeps every line within ``tol``;
    uncertain (opposite-side) lines that do not fit are dropped rather than ending the run.
    Returns a list of runs, each a list of lines, of at least ``min_lines`` lines.
    """
    if not lines:
        return []
    A, y = line_rows(lines, alpha_deg, side)  # once: a run's fit takes its rows
    certain = np.array([ln.certain for ln in lines], dtype=np.bool_)
    flat, off = _segment_indices(A, y, certain, float(tol), int(min_lines))
    return [[lines[i] for i in flat[off[r] : off[r + 1]]] for r in range(len(off) - 1)]


@njit(cache=True)
def _fits(A, y, idx, m, tol):
    """The least-squares occluder of lines idx[:m] leaves every one within tol (as _fit_rows:
    the 2×2 normal equations, least squares when they are singular)."""
    a11 = 0.0
    a12 = 0.0
    a22 = 0.0
    b1 = 0.0
    b2 = 0.0
    for k in range(m):
        i = idx[k]
        a11 += A[i, 0] * A[i, 0]
        a12 += A[i, 0] * A[i, 1]
        a22 += A[i, 1] * A[i, 1]
        b1 += A[i, 0] * y[i]
        b2 += A[i, 1] * y[i]
    det = a11 * a22 - a12 * a12
    if det > 1e-12 * max(a11 * a22, 1e-300):
        qx = (a22 * b1 - a12 * b2) / det
        qz = (a11 * b2 - a12 * b1) / det
    else:
        Am = np.empty((m, 2))
        ym = np.empty(m)
        for k in range(m):
            Am[k, 0] = A[idx[k], 0]
            Am[k, 1] = A[idx[k], 1]
            ym[k] = y[idx[k]]
        q, _ = _qr_solve(Am, ym, 2.220446049250313e-16 * max(m, 2))
        qx = q[0]
        qz = q[1]
    for k in range(m):
        i = idx[k]
        if abs(A[i, 0] * qx + A[i, 1] * qz - y[i]) > tol:
            return False
    return True


@njit(cache=True)
def _segment_indices(A, y, certain, tol, min_lines):
    """segment_runs on the lines' rows: (indices of the runs' lines, run offsets)."""
    n = len(y)
    cur = np.empty(n + 1, np.int64)
    m = 0
    flat = np.empty(n, np.int64)
    nf = 0
    off = np.zeros(n + 1, np.int64)
    nr = 0
    for i in range(n):
        cur[m] = i
        if m + 1 < 3:
            m += 1
            continue
        if _fits(A, y, cur, m + 1, tol):
            m += 1
            continue
        if not certain[i]:
            continue
        if m >= min_lines:
            for k in range(m):
                flat[nf] = cur[k]
                nf += 1
            nr += 1
            off[nr] = nf
            cur[0] = i
            m = 1
        else:
            # drop the head, keep the line; then drop uncertain lines from the head
            for k in range(1, m):
                cur[k - 1] = cur[k]
            if m >= 1:
                cur[m - 1] = i
            else:
                cur[0] = i
                m = 1
            while m > 1 and not certain[cur[0]]:
                for k in range(1, m):
                    cur[k - 1] = cur[k]
                m -= 1
    if m >= min_lines and _fits(A, y, cur, m, tol):
        for k in range(m):
            flat[nf] = cur[k]
            nf += 1
        nr += 1
        off[nr] = nf
    return flat[:nf], off[: nr + 1]
