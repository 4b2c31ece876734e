"""The forward model: from a cross-section to its visible measure V and the parts of eq. 8.

V(phi_i, phi_r) — the paper's f_r (eq. 2) in flatland — is the total length of the facets in the
sample's half-vector bin that are lit from phi_i and seen from phi_r (CONVENTIONS.md §3). Eq. 8:

    V = d(h) − d_m(i, r) − d_m(r, i) + d_c(i, r)

with d(h) the length of facets in the bin (eq. 4), d_m(i, r) the part of it occluded from phi_i
(eq. 5), d_m(r, i) the part occluded from phi_r (eq. 6), d_c the part occluded from both (eq. 7).
Cost: O(G·N) for G grid angles and N facets (visibility by the horizon, estimation.visibility).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from estimation._kernels import grid_scatter, lit_boundaries
from estimation.budget import charge_forward
from estimation.grid import grid_angles, half_vector_bin
from estimation.profile import Profile
from estimation.visibility import both_lit, lit_boundary

#: Upper bound on elements of one (rows × facets) work block; bounds memory for large profiles.
_BLOCK = 1 << 21


@dataclass(frozen=True)
class Eq8Parts:
    """The parts of eq. 8 on the grid, each of shape (G, G) indexed [phi_i, phi_r]."""

    phi_deg: np.ndarray
    V: np.ndarray
    d: np.ndarray
    dm_i: np.ndarray
    dm_r: np.ndarray
    dc: np.ndarray


def grid_boundaries(profile: Profile, phi_deg: np.ndarray) -> np.ndarray:
    """The lit boundaries of :func:`estimation.visibility.lit_boundary`, transposed to (N, G),
    from the compiled kernel (estimation._kernels.lit_boundaries; the same arithmetic)."""
    rad = np.radians(phi_deg)
    return lit_boundaries(
        profile.x - profile.x[0],
        profile.z - profile.z[0],
        np.sin(rad),
        np.cos(rad),
        phi_deg > 90.0,
        profile.periodic,
        float(profile.width),
    )


@lru_cache(maxsize=8)
def grid_directions(step_deg: float):
    """The grid's angles (degrees), their sines and cosines, and which lie past 90°."""
    phi = grid_angles(step_deg)
    rad = np.radians(phi)
    return phi, np.sin(rad), np.cos(rad), phi > 90.0


def _accumulate(profile: Profile, step_deg: float, parts: bool):
    # grid_boundaries and the profile's lengths and normals, with the grid's directions and the
    # facets' differences computed once (the estimator calls this thousands of times)
    phi, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    x, z = profile.x, profile.z
    dx, dz = np.diff(x), np.diff(z)
    cT = lit_boundaries(
        x - x[0], z - z[0], sin_phi, cos_phi, past, profile.periodic, float(x[-1] - x[0])
    )
    hbin = half_vector_bin(np.degrees(np.arctan2(dx, -dz)), step_deg)
    out = grid_scatter(cT, past, np.hypot(dx, dz), hbin, parts)
    charge_forward(dx.size, phi.size)  # the estimator's work budget (estimation.budget)
    return phi, out


def visible_measure(profile: Profile, step_deg: float = 1.0) -> np.ndarray:
    """V(phi_i, phi_r) on the grid of step ``step_deg`` (degrees), shape (G, G), indexed
    [phi_i, phi_r] with phi = s, 2s, …; units: the profile's length unit. Eq. 2 / eq. 8."""
    return _accumulate(profile, step_deg, parts=False)[1][0]


def eq8_parts(profile: Profile, step_deg: float = 1.0) -> Eq8Parts:
    """V and its parts d, d_m(i,r), d_m(r,i), d_c of eq. 8, each computed on its own."""
    phi, out = _accumulate(profile, step_deg, parts=True)
    return Eq8Parts(phi, *out)


def normal_distribution(profile: Profile, step_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """d(h) of eq. 4 on the half-vector grid h = m·s/2, m = 1 … 2G+1 (degrees; length unit).

    Returns ``(h_deg, d)``: the total facet length whose normal lies in [h − s/4, h + s/4).
    """
    g = grid_angles(step_deg).size
    m = half_vector_bin(profile.alpha_deg, step_deg)
    h_index = np.arange(1, 2 * g + 2)
    d = np.bincount(m, profile.lengths, minlength=2 * g + 2)[1 : 2 * g + 2]
    return h_index * step_deg / 2.0, d


def visible_measure_at(profile: Profile, phi_i_deg, phi_r_deg, acceptance_deg: float):
    """V for arbitrary direction pairs: the length of facets with alpha in
    [h − a/4, h + a/4) (h = (phi_i + phi_r)/2, a the detector's acceptance in phi_r, degrees)
    lit from phi_i and seen from phi_r. Broadcasts ``phi_i_deg`` against ``phi_r_deg``.

    On grid points with a = s this equals :func:`visible_measure`. Used by the virtual sample.
    """
    pi, pr = np.broadcast_arrays(
        np.asarray(phi_i_deg, dtype=float), np.asarray(phi_r_deg, dtype=float)
    )
    shape = pi.shape
    pi, pr = pi.ravel(), pr.ravel()
    out = np.zeros(pi.size)
    alpha = profile.alpha_deg
    L = profile.lengths
    rows = max(1, _BLOCK // max(profile.n_facets, 1) // 2)
    for a0 in range(0, pi.size, rows):
        a1 = min(pi.size, a0 + rows)
        bi, bri = lit_boundary(profile, pi[a0:a1])
        br, brr = lit_boundary(profile, pr[a0:a1])
        h = 0.5 * (pi[a0:a1] + pr[a0:a1])[:, None]
        q = (alpha[None, :] - h) / acceptance_deg
        inside = (q >= -0.25) & (q < 0.25)
        vis = both_lit(bi, bri[:, None], br, brr[:, None])
        out[a0:a1] = np.where(inside, vis * L[None, :], 0.0).sum(axis=1)
    return out.reshape(shape)
