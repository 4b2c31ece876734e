"""Exact visibility of facets from a direction, by the horizon (running extremum) of the profile.

For a direction phi (degrees, CONVENTIONS.md §1; d = (cos phi, sin phi)) define, for every point p,
u(p) = p_x sin phi − p_z cos phi — the coordinate across the rays. A ray from p toward d is blocked
exactly when some point q further along the ray's travel (q_x > p_x if phi < 90°, q_x < p_x if
phi > 90°) lies above the ray, i.e. u(q) < u(p) for phi < 90° and u(q) > u(p) for phi > 90°.
Because the profile is piecewise linear, the extremum of u over the rest of the profile is taken at
vertices: a suffix minimum (phi < 90°) or a prefix maximum (phi > 90°) of the vertex values. One
direction therefore costs O(N) for N facets. A facet faces phi when n · d > 0, which is
du_k = u_{k+1} − u_k > 0 (n = (−dz, dx)/L). Derivation: docs/forward-model.md.

Along facet k, points are p(t) = v_k + t (v_{k+1} − v_k), t in [0, 1], and u is linear in t. The lit
set of a front-facing facet is one interval anchored at an end:

* phi ≤ 90°: [0, c] with c = clip((min_{j>k} u_j − u_k) / du_k, 0, 1)  (the shadow falls on the end
  nearer the occluder, which is on the right);
* phi > 90°: [c, 1] with c = clip((max_{j≤k} u_j − u_k) / du_k, 0, 1).

A back-facing facet is entirely unlit (c = 0 on the left-anchored side, c = 1 on the right).
Grazing counts as lit (equality in the tests above). A periodic profile of period P adds the
neighbouring periods' horizon: min u + P sin phi on the right, max u − P sin phi on the left.
"""

from __future__ import annotations

import numpy as np

from estimation.profile import Profile

#: Upper bound on the elements of one block of directions × vertices (bounds peak memory).
_BLOCK = 1 << 20


def lit_boundary(profile: Profile, phi_deg) -> tuple[np.ndarray, np.ndarray]:
    """The lit interval of every facet from every direction in ``phi_deg``.

    Parameters
    ----------
    profile : Profile
    phi_deg : array_like, shape (G,)
        Directions, in-plane angle in degrees, 0 < phi < 180.

    Returns
    -------
    c : ndarray, shape (G, N)
        Boundary parameter of the lit interval on each facet (t = 0 at vertex k).
    right : ndarray of bool, shape (G,)
        True where the lit interval is [c, 1] (phi > 90°); otherwise it is [0, c].
    """
    phi = np.atleast_1d(np.asarray(phi_deg, dtype=float))
    right = phi > 90.0
    c = np.empty((phi.size, profile.n_facets))
    rows = max(1, _BLOCK // (profile.n_facets + 1))
    for side in (False, True):
        idx = np.flatnonzero(right == side)
        for b0 in range(0, idx.size, rows):
            sel = idx[b0 : b0 + rows]
            c[sel] = _boundary_block(profile, phi[sel], side)
    return c, right


def _boundary_block(profile: Profile, phi: np.ndarray, right: bool) -> np.ndarray:
    """:func:`lit_boundary` for directions all on one side of the zenith."""
    rad = np.radians(phi)
    # Work relative to the first vertex: smaller magnitudes, smaller rounding in u differences.
    x = profile.x - profile.x[0]
    z = profile.z - profile.z[0]
    s, co = np.sin(rad)[:, None], np.cos(rad)[:, None]
    u = x[None, :] * s - z[None, :] * co  # (B, N+1)
    du = np.diff(u, axis=1)  # > 0 where the facet faces phi
    if not right:
        horizon = np.minimum.accumulate(u[:, ::-1], axis=1)[:, ::-1][:, 1:]  # min_{j>k} u_j
        if profile.periodic:
            horizon = np.minimum(horizon, u.min(axis=1, keepdims=True) + profile.width * s)
    else:
        horizon = np.maximum.accumulate(u, axis=1)[:, :-1]  # max_{j<=k} u_j
        if profile.periodic:
            horizon = np.maximum(horizon, u.max(axis=1, keepdims=True) - profile.width * s)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (horizon - u[:, :-1]) / du
    np.clip(frac, 0.0, 1.0, out=frac)
    return np.where(du > 0, frac, 1.0 if right else 0.0)


def lit_fraction(c: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Length fraction of each facet that is lit, from :func:`lit_boundary`'s output."""
    r = np.asarray(right)[..., None] if np.ndim(right) == np.ndim(c) - 1 else right
    return np.where(r, 1.0 - c, c)


def both_lit(c1, right1, c2, right2) -> np.ndarray:
    """Fraction of a facet lit from two directions: |I1 ∩ I2| for the anchored intervals."""
    both_left = np.minimum(c1, c2)
    both_right = 1.0 - np.maximum(c1, c2)
    mixed12 = np.maximum(c1 - c2, 0.0)  # [0, c1] ∩ [c2, 1]
    mixed21 = np.maximum(c2 - c1, 0.0)  # [c1, 1] ∩ [0, c2]
    return np.where(
        right1, np.where(right2, both_right, mixed21), np.where(right2, mixed12, both_left)
    )
