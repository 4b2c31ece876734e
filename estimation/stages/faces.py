"""Stage 1 of the estimator (paper §3.2–3.4): the main faces of V and their occluders.

Each half-vector line of V with a maximum above the noise is a main face: its length d(h)
(eq. 11), its normal (the bin centre, or fixed inside the bin by concurrent grazing lines), its
occluding vertices from the runs of concurrent grazing lines (eqs. 12–16,
estimation.occluders) and its half-plane constraints for the join. Also, once a join has placed
the faces, each occluder in the profile's frame (:func:`absolute_occluders`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation import linalg
from estimation.faces import HalfVectorLine, half_vector_lines
from estimation.occluders import (
    GrazingLine,
    Occluder,
    fit_occluder,
    refine_alpha,
    segment_runs,
    successive_intersections,
)
from estimation.profile import Profile
from estimation.stages.common import facet_positions, sigma_v


@dataclass
class FaceEstimate:
    """One main face: its half-vector bin ``m`` (centre ``h_deg``), normal, length (d(h), or
    longer once the join extends a partial face), samples, occluders and half-plane rows."""

    m: int
    h_deg: float
    alpha_deg: float
    length: float
    n_samples: int
    occluders: list[Occluder] = field(default_factory=list)
    alpha_refined: bool = False
    right_hp: np.ndarray | None = None
    left_hp: np.ndarray | None = None
    partial: bool = False  # the maximum is reached at one sample only: maybe never fully seen


def _face_length(line: HalfVectorLine, noise) -> float:
    top = float(line.vmax)
    if noise[0] == 0 and noise[1] == 0:
        return top
    # noisy: the maximum is biased upward; average the samples within the noise of the top
    sig = float(sigma_v(top, noise)) / np.sqrt(np.maximum(line.n_measurements.max(), 1))
    plateau = line.value[line.value >= top - 2.5 * sig]
    return float(np.mean(plateau))


def _grazing_lines(line: HalfVectorLine, L: float, tol_sigma: float):
    """Usable grazing lines of a face: same-side samples (certain) for each side, and
    opposite-side samples read as right-side shadows (``either``, resolved by the join).
    Each list in the order the join reads it (right and either by phi, left by −phi)."""
    a, b = line.phi_a, line.phi_b
    sigma = L - line.value
    use = (sigma > tol_sigma) & (sigma < L - tol_sigma)
    right = use & (b <= 90.0)
    left = use & ~right & (a >= 90.0)
    either = use & ~right & ~left

    def lines(sel, phi, key):
        idx = np.flatnonzero(sel)
        idx = idx[np.argsort(key[idx], kind="stable")]
        return [GrazingLine(float(phi[i]), float(sigma[i]), True) for i in idx]

    return lines(right, a, a), lines(left, b, -b), lines(either, a, a)


def _half_planes(line: HalfVectorLine, L: float, alpha: float, tol_sigma: float):
    """(sin, cos, u_B) rows for the right and left half-plane constraints of a face
    (estimation.join): certain grazing samples and the directions of fully lit pairs."""
    a, b = line.phi_a, line.phi_b
    sigma = L - line.value
    use = ~(sigma >= L - tol_sigma)
    lit = sigma <= tol_sigma
    s = np.where(lit, 0.0, sigma)
    right = use & ((b <= 90.0) | lit) & (a < 90.0)
    left = use & ((a >= 90.0) | lit) & (b > 90.0)

    def rows(sel, phi_deg, sign):
        if not sel.any():
            return np.zeros((0, 3))
        phi = np.radians(phi_deg[sel])
        uB = sign * s[sel] * np.cos(phi - np.radians(alpha))
        return np.stack([np.sin(phi), np.cos(phi), uB], axis=1)

    return rows(right, a, -1.0), rows(left, b, 1.0)


def _run_occluder(run, alpha, side, tol, store):
    q, res = fit_occluder(run, alpha, side)
    phi = np.radians([g.phi_deg for g in run])
    A = np.stack([np.sin(phi), -np.cos(phi)], 1)
    rms = float(np.sqrt(np.mean(res**2)))
    # trace of (AᵀA)⁻¹ for the 2 × 2 normal matrix, in closed form (order-fixed sums)
    G = linalg.gram(A)
    det = G[0, 0] * G[1, 1] - G[0, 1] * G[1, 0]
    if det > 0 and np.isfinite(det):
        std = float(np.sqrt(max((G[0, 0] + G[1, 1]) / det, 0.0))) * max(rms, tol / 3)
    else:
        std = np.inf
    phis = [g.phi_deg for g in run]
    return Occluder(
        side=side,
        rel=q,
        n_lines=len(run),
        phi_range=(float(min(phis)), float(max(phis))),
        rms=rms,
        std=std,
        intersections=successive_intersections(run, alpha, side) if store else [],
    )


def _occluders_for(lines_by_side, alpha, tol, store_intersections=True):
    occ = []
    for side, lines in lines_by_side.items():
        if side == "either":
            for run in segment_runs(lines, alpha, "right", tol):
                o = _run_occluder(run, alpha, "right", tol, store_intersections)
                h = 2 * alpha
                mirrored = [GrazingLine(h - g.phi_deg, g.sigma, True) for g in run]
                o.side = "either"
                o.rel_alt = fit_occluder(mirrored, alpha, "left")[0]
                occ.append(o)
            continue
        for run in segment_runs(lines, alpha, side, tol):
            occ.append(_run_occluder(run, alpha, side, tol, store_intersections))
    return occ


def _refined_normals(occ, by_side, h_deg: float, half_bin: float, exact: bool):
    """(alpha, n_lines) from every first-pass run that fixes the normal inside the bin
    (estimation.occluders.refine_alpha). With exact data the run must be concurrent to rounding
    at that normal — a run that only looked concurrent under the bin's tolerance is not used —
    and opposite-side ("either") runs count too — with care: the left reading of a run is the
    mirror image of its right reading, so both are exactly concurrent, at alpha and at
    2h − alpha. Such a run fixes the normal only when the two agree (the normal on the bin
    centre) or when a same-side run picks one of them."""
    certain, mirrored_pairs = [], []
    rtol = 1e-7 if exact else None
    for o in occ:
        if o.side == "either" and not exact:
            continue
        run = [g for g in by_side[o.side] if o.phi_range[0] <= g.phi_deg <= o.phi_range[1]]
        if o.side != "either":
            a = refine_alpha(run, o.side, h_deg, half_bin, rtol=rtol)
            if a is not None:
                certain.append((a, o.n_lines))
            continue
        mirrored = [GrazingLine(2 * h_deg - g.phi_deg, g.sigma, True) for g in run]
        found = [
            a
            for lines, side in ((run, "right"), (mirrored, "left"))
            if (a := refine_alpha(lines, side, h_deg, half_bin, rtol=rtol)) is not None
        ]
        if len(found) == 2 and abs(found[0] - found[1]) <= 1e-6:
            certain.append((found[0], o.n_lines))
        elif found:
            mirrored_pairs.append((found, o.n_lines))
    out = list(certain)
    for found, n in mirrored_pairs:  # kept only where a same-side run agrees with one reading
        for a in found:
            if any(abs(a - c) <= 1e-6 for c, _ in certain):
                out.append((a, n))
    return out


def _consensus_normal(refined, exact: bool) -> float:
    """One normal from the runs' estimates: their weighted mean (noisy data), or with exact
    data the value that the most grazing lines agree on (to 1e-6°)."""
    a = np.array([x for x, _ in refined])
    w = np.array([n for _, n in refined], float)
    if not exact:
        return float(np.sum(a * w) / w.sum())
    support = [(w[np.abs(a - x) <= 1e-6].sum(), x) for x in a]
    return float(max(support)[1])


def extract_faces(
    V: np.ndarray, step_deg: float, noise, top: float, lines: list[HalfVectorLine] | None = None
) -> list[FaceEstimate]:
    """Steps 1–2: main faces and their occluders. ``lines``: V's half-vector lines, if the
    caller has them already (estimation.faces.half_vector_lines(V, step_deg))."""
    if lines is None:
        lines = half_vector_lines(V, step_deg)
    floor, rel = noise
    exact = floor == 0 and rel == 0
    threshold = 1e-9 * top if exact else max(6.0 * floor, 1e-3 * top)
    faces = []
    half_bin = step_deg / 4.0
    for line in lines:
        if line.value.size == 0 or line.vmax <= threshold:
            continue
        L = _face_length(line, noise)
        sig = float(sigma_v(L, noise))
        tol_sigma = 1e-9 * L if exact else 3.0 * sig
        right, left, either = _grazing_lines(line, L, tol_sigma)
        by_side = {"right": right, "left": left, "either": either}
        base_tol = 1e-9 * max(top, L) if exact else 3.0 * sig
        alpha = line.h_deg
        # first pass with the bin centre: the normal may be anywhere in the bin
        tol = base_tol + L * np.radians(half_bin)
        occ = _occluders_for(by_side, alpha, tol, False)
        refined = _refined_normals(occ, by_side, line.h_deg, half_bin, exact)
        if refined:
            alpha = _consensus_normal(refined, exact)
        if refined and not exact:
            occ2 = _occluders_for(by_side, alpha, base_tol, True)
            if sum(o.n_lines for o in occ2) < sum(o.n_lines for o in occ):
                # the refined normal explains fewer grazing lines than the bin centre did: the
                # first pass merged lines of different occluders; keep the centre
                refined, alpha = [], line.h_deg
        tol = base_tol + (0.0 if refined else L * np.radians(half_bin))
        occ = _occluders_for(by_side, alpha, tol, True)
        rhp, lhp = _half_planes(line, L, alpha, tol_sigma)
        partial = int(np.sum(line.value >= L - (tol_sigma if exact else sig))) < 2
        faces.append(
            FaceEstimate(
                line.m,
                line.h_deg,
                alpha,
                L,
                int(line.value.size),
                occ,
                bool(refined),
                rhp,
                lhp,
                partial,
            )
        )
    return faces


def absolute_occluders(faces, order, prof: Profile, step_deg: float, measured=None) -> np.ndarray:
    """Each occluder in the profile's frame. An occluder was found relative to the end (right)
    or start (left) of the face's *visible* part; a partial face's visible part is ``measured``
    long (d(h)) and sits at one end of the facet, which one the join decided. Of the readings
    (either anchor; for an "either" occluder also the mirror one), the one nearest a vertex."""
    verts = np.stack([prof.x, prof.z], 1)
    pts = []
    for pos, f in zip(facet_positions(faces, order, prof, step_deg), order, strict=True):
        start, end = verts[pos], verts[pos + 1]
        rights, lefts = [end], [start]
        if measured is not None and measured[f] < faces[f].length:
            a = np.radians(faces[f].alpha_deg)
            seen = measured[f] * np.array([np.sin(a), -np.cos(a)])
            rights.append(start + seen)  # hidden part at the end
            lefts.append(end - seen)  # hidden part at the start
        for o in faces[f].occluders:
            if o.side == "either":
                cands = [r + o.rel for r in rights] + [q + o.rel_alt for q in lefts]
            else:
                cands = [
                    (r if o.side == "right" else q) + o.rel
                    for r, q in zip(rights, lefts, strict=True)
                ]
            dist = [float(np.min(np.hypot(*(verts - c).T))) for c in cands]
            pts.append(cands[int(np.argmin(dist))])
    return np.array(pts).reshape(-1, 2)
