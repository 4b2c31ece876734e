"""An independent brute-force ray caster for the flatland visible measure.

It shares no code with estimation/: each facet is cut into M equal pieces; the midpoint of each
piece is tested by casting rays toward phi_i and phi_r and intersecting them with every other
segment of the profile (and, for a periodic profile, with enough neighbouring periods). A piece
counts when the facet faces both directions and neither ray is blocked. The sampling error is at
most one piece length per shadow boundary: |V_brute − V| ≤ Σ 2·L_k/M over the facets in the bin.
"""

from __future__ import annotations

import numpy as np


def _segments(x, z, periodic, copies):
    if not periodic:
        return x[:-1], z[:-1], x[1:], z[1:]
    P = x[-1] - x[0]
    xs = np.concatenate([x + m * P for m in range(-copies, copies + 1)])
    zs = np.concatenate([z for _ in range(-copies, copies + 1)])
    return xs[:-1], zs[:-1], xs[1:], zs[1:]


def _blocked(px, pz, phi_deg, segs, own):
    """For sample points (px, pz), is the ray toward phi blocked by any segment but ``own``?"""
    ax, az, bx, bz = segs
    dx, dz = np.cos(np.radians(phi_deg)), np.sin(np.radians(phi_deg))
    ex, ez = bx - ax, bz - az  # segment vectors (S,)
    # Solve p + t d = a + u e  ->  t d - u e = a - p
    det = -dx * ez + dz * ex  # det [[dx, -ex], [dz, -ez]]
    rx = ax[None, :] - px[:, None]
    rz = az[None, :] - pz[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rx * -ez[None, :] + ex[None, :] * rz) / det[None, :]
        u = (dx * rz - dz * rx) / det[None, :]
    scale = max(np.ptp(ax) + np.ptp(az), 1e-300)
    hit = (t > 1e-9 * scale) & (u >= 0) & (u <= 1) & (det[None, :] != 0)
    hit[np.arange(px.size), own] = False
    return hit.any(axis=1)


def brute_force_V(x, z, phi_i, phi_r, acceptance_deg, samples=400, periodic=False):
    """V(phi_i, phi_r) by sampling; returns (V, bound) with bound the sampling-error bound."""
    x = np.asarray(x, float)
    z = np.asarray(z, float)
    n = x.size - 1
    copies = 0
    if periodic:
        # enough periods that a ray at 1 degree from grazing leaves the profile's height band
        P = x[-1] - x[0]
        copies = int(np.ceil((np.ptp(z) / np.tan(np.radians(1.0))) / P)) + 1
    segs = _segments(x, z, periodic, copies)
    offset = copies * n  # index of the base period's first segment
    h = 0.5 * (phi_i + phi_r)
    V = 0.0
    bound = 0.0
    for k in range(n):
        dx, dz = x[k + 1] - x[k], z[k + 1] - z[k]
        alpha = np.degrees(np.arctan2(dx, -dz))
        if not (h - acceptance_deg / 4 <= alpha < h + acceptance_deg / 4):
            continue
        L = np.hypot(dx, dz)
        nx, nz = -dz / L, dx / L
        faces = all(
            nx * np.cos(np.radians(p)) + nz * np.sin(np.radians(p)) > 0 for p in (phi_i, phi_r)
        )
        bound += 2 * L / samples
        if not faces:
            continue
        t = (np.arange(samples) + 0.5) / samples
        px, pz = x[k] + t * dx, z[k] + t * dz
        own = np.full(samples, offset + k)
        ok = ~_blocked(px, pz, phi_i, segs, own) & ~_blocked(px, pz, phi_r, segs, own)
        V += L * ok.mean()
    return V, bound
