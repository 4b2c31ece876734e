"""The cross-section type: a height profile of mirror facets (docs/conventions.md §2).

A profile is a polyline of vertices (x_j, z_j) with strictly increasing x; facet k joins vertex k to
vertex k+1. Finite by default (rays passing its ends escape); periodic as an option (one period of
an infinite repetition, which needs z_N = z_0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation.errors import InputError


@dataclass(frozen=True, eq=False)
class Profile:
    """A cross-section.

    Parameters
    ----------
    x, z : array_like, shape (N + 1,)
        Vertex coordinates in the profile's length unit; x strictly increasing.
    periodic : bool
        One period of an infinite repetition with period ``x[-1] - x[0]``; needs ``z[-1] == z[0]``.
    """

    x: np.ndarray
    z: np.ndarray
    periodic: bool = False
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = np.array(self.x, dtype=float, copy=True).ravel()
        z = np.array(self.z, dtype=float, copy=True).ravel()
        if x.shape != z.shape:
            raise InputError(f"x and z differ in length ({x.size} and {z.size})")
        if x.size < 2:
            raise InputError(f"a profile needs at least two vertices, got {x.size}")
        bad = ~(np.isfinite(x) & np.isfinite(z))
        if bad.any():
            raise InputError(f"vertex {int(np.argmax(bad))} is not finite")
        steps = np.diff(x)
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0))
            raise InputError(f"x must increase strictly: vertex {k + 1} has x <= vertex {k}")
        if self.periodic:
            scale = max(np.ptp(z), np.ptp(x))
            if abs(z[-1] - z[0]) > 1e-9 * scale:
                raise InputError("a periodic profile needs its last z equal to its first z")
            z[-1] = z[0]
        x.setflags(write=False)
        z.setflags(write=False)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "z", z)

    @property
    def n_facets(self) -> int:
        return self.x.size - 1

    @property
    def width(self) -> float:
        """Horizontal width W = x_N − x_0 (the period, for a periodic profile)."""
        return float(self.x[-1] - self.x[0])

    @property
    def dx(self) -> np.ndarray:
        return np.diff(self.x)

    @property
    def dz(self) -> np.ndarray:
        return np.diff(self.z)

    @property
    def lengths(self) -> np.ndarray:
        """Facet lengths, shape (N,)."""
        return np.hypot(self.dx, self.dz)

    @property
    def normals(self) -> np.ndarray:
        """Unit upward facet normals (n_x, n_z), shape (N, 2): n = (−dz, dx) / length."""
        L = self.lengths
        return np.stack([-self.dz / L, self.dx / L], axis=1)

    @property
    def alpha_deg(self) -> np.ndarray:
        """In-plane angle of each facet normal, alpha = atan2(dx, −dz) in (0°, 180°)."""
        return np.degrees(np.arctan2(self.dx, -self.dz))

    def translated(self, dx: float = 0.0, dz: float = 0.0) -> Profile:
        return Profile(self.x + dx, self.z + dz, self.periodic)

    def normalised(self) -> Profile:
        """The same shape with its first vertex at (0, 0)."""
        return self.translated(-self.x[0], -self.z[0])

    def scaled(self, factor: float) -> Profile:
        return Profile(self.x * factor, self.z * factor, self.periodic)

    def mirrored(self) -> Profile:
        """Reflection x → −x (vertex order reversed so x still increases)."""
        return Profile(-self.x[::-1], self.z[::-1], self.periodic)

    def __repr__(self) -> str:
        kind = "periodic" if self.periodic else "finite"
        return f"Profile({self.n_facets} facets, width {self.width:g}, {kind})"
