"""What several of the estimator's stages share: the noise of one sample of V, the face vectors,
residuals against V, which facet of a profile carries each face of a join, and the
candidate joins they pass on (:class:`JoinCandidate`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.grid import half_vector_bin
from estimation.profile import Profile


class SeenProfiles:
    """The vertex arrays of the profiles judged so far, to skip one reached again through another
    search option: ``has(v, atol)`` is ``any(u.shape == v.shape and np.allclose(u, v, rtol=0,
    atol=atol) for u in seen)``, one vectorised test per vertex count instead of one call per
    profile."""

    def __init__(self) -> None:
        self._by_shape: dict[tuple[int, ...], list[np.ndarray]] = {}
        self._stacked: dict[tuple[int, ...], np.ndarray] = {}

    def __len__(self) -> int:
        return sum(len(v) for v in self._by_shape.values())

    def append(self, verts: np.ndarray) -> None:
        self._by_shape.setdefault(verts.shape, []).append(verts)
        self._stacked.pop(verts.shape, None)

    def has(self, verts: np.ndarray, atol: float) -> bool:
        group = self._by_shape.get(verts.shape)
        if not group:
            return False
        stack = self._stacked.get(verts.shape)
        if stack is None:
            stack = self._stacked[verts.shape] = np.stack(group)
        close = np.abs(stack - verts[None]) <= atol
        return bool(np.any(np.all(close.reshape(close.shape[0], -1), axis=1)))


def sigma_v(value, noise):
    """σ of one sample of V of ``value``: ``noise`` is (absolute floor, relative)."""
    floor, rel = noise
    return np.sqrt(floor**2 + (rel * np.asarray(value)) ** 2)


def face_vectors(faces) -> np.ndarray:
    """(n, 2) vectors L·(sin alpha, −cos alpha) of the faces."""
    a = np.radians([f.alpha_deg for f in faces])
    L = np.array([f.length for f in faces])
    return np.stack([L * np.sin(a), -L * np.cos(a)], axis=1)


def chi_square(
    Vm: np.ndarray, V: np.ndarray, mask: np.ndarray, noise: tuple[float, float]
) -> float:
    """Σ ((Vm − V) / σ)² over the samples of ``mask``, σ = :func:`sigma_v` of V (the units
    cancel), at least 1e-9 of max V: with no noise floor a zero sample has σ = 0, and a model
    that is not zero there costs a finite but overwhelming amount instead of inf (inf − inf is
    no answer)."""
    v = V[mask]
    sig = np.maximum(sigma_v(v, noise), 1e-9 * float(np.max(np.abs(v), initial=0.0)) or 1e-300)
    return float(np.sum(((Vm[mask] - v) / sig) ** 2))


def residual(Vm: np.ndarray, V: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(max |Vm − V|, rms of Vm − V) over the measured samples."""
    # the full grid (exact experiment data) needs no gather: the same values in the same order
    r = (Vm - V).ravel() if mask.all() else (Vm - V)[mask]
    return float(np.max(np.abs(r))) if r.size else 0.0, float(np.sqrt(np.mean(r**2)))


def facet_positions(faces, order, prof: Profile, step_deg: float) -> list[int]:
    """Index of the profile facet that carries each face of ``order`` (fillers are skipped)."""
    bins = half_vector_bin(prof.alpha_deg, step_deg)
    out, k = [], 0
    for f in order:
        while k < prof.n_facets and bins[k] != faces[f].m:
            k += 1
        out.append(min(k, prof.n_facets - 1))
        k += 1
    return out


@dataclass(frozen=True)
class JoinCandidate:
    """One join as the forward model judged it: its residuals against V, the order of the main
    faces, the profile (fillers included), its V and each face's extension δ (face index
    order). Frozen: the stages keep lists of candidates and a best one, and replace, never
    change, them."""

    rms: float
    max: float
    order: tuple[int, ...]
    profile: Profile
    V_model: np.ndarray
    ext: tuple[float, ...]
