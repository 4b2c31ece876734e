"""Stage 3 of the estimator: confirm each join with the forward model. Every distinct profile
the search found is simulated; a join "reproduces V" when its residual is within the noise, and
the count of those says whether the BRDF decides between them (ambiguity)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.forward import visible_measure
from estimation.join import JoinResult
from estimation.profile import Profile
from estimation.stages.common import JoinCandidate, SeenProfiles, residual, sigma_v


@dataclass
class Confirmation:
    """The judged joins (in the search's order; the caller ranks them), how many reproduce V,
    the vertices of every profile seen (later searches skip those) and the tolerances."""

    candidates: list[JoinCandidate]
    reproducing: int
    seen: SeenProfiles
    tol_max: float  # exact data: the max residual of a join that reproduces V
    tol_rms: float  # noisy data: the rms residual of one


def reproduce_tolerances(
    V: np.ndarray, mask: np.ndarray, noise: tuple[float, float], top: float
) -> tuple[float, float]:
    """(max, rms) residual within which a join reproduces V: 1e-6 of max V for exact data;
    with noise from σ of one sample, with a margin of √2 where both orders were measured (the
    faces and occluders come from their average, and the margin accepted the right join more
    often in the noisy experiment: docs/estimator.md §4)."""
    exact = noise == (0.0, 0.0)
    raw = np.where(mask & mask.T, np.sqrt(2.0), 1.0)
    sig_all = (sigma_v(np.where(mask, V, 0.0), noise) * raw)[mask]
    tol_max = 1e-6 * top if exact else 4.0 * float(np.max(sig_all))
    return tol_max, 1.5 * float(np.sqrt(np.mean(sig_all**2)))


def confirm_joins(
    result: JoinResult,
    scale: float,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    noise: tuple[float, float],
    top: float,
) -> Confirmation:
    """Each distinct join of ``result`` judged by the forward model against V (``scale``: the
    faces' total length, for telling profiles apart)."""
    exact = noise == (0.0, 0.0)
    tol_max, tol_rms = reproduce_tolerances(V, mask, noise, top)
    candidates = []
    reproducing = 0
    seen = SeenProfiles()
    for order, ext, verts in zip(result.orders, result.extensions, result.vertices, strict=True):
        if seen.has(verts, 1e-12 * scale):
            continue  # the same profile reached through another search option
        seen.append(verts)
        prof = Profile(verts[:, 0], verts[:, 1])
        Vm = visible_measure(prof, step_deg)
        rmax, rrms = residual(Vm, V, mask)
        ok = rmax <= tol_max if exact else rrms <= tol_rms
        reproducing += ok
        candidates.append(JoinCandidate(rrms, rmax, order, prof, Vm, ext))
    return Confirmation(candidates, reproducing, seen, tol_max, tol_rms)
