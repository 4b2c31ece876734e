"""The virtual world: what photocurrent the detector sees now (docs/drivers-lamp-detector.md).

    signal = responsivity · P(phi_i, phi_r, theta) · lamp output fraction      (A)

with P the sample's :meth:`power` (W) at the TRUE physical arm angles, irradiance E at full lamp
output, and the detector's acceptance s. Dark current, gain and noise belong to the detector
emulator (:mod:`drivers.sim.scpi_detector`), which calls :meth:`SimWorld.signal` for every
reading. The arms block each other when they are closer than ``min_separation_deg`` (the light
arm shadows the sample or the detector arm sits in the beam): then no light reaches the detector
and the signal is 0, so the meter reads its dark current only.

Wiring (one line each; the instrument factory does this)::

    world = SimWorld.wire(clock, sample, lamp=lamp_emulator, angles_fn=gonio_emulator.true_angles)
    meter = ScpiDetectorEmulator(clock, world.signal)

``angles_fn() -> {"light": phi_i, "detector": phi_r, "tilt": theta}`` in degrees (``tilt``
optional, default 90); ``lamp`` is anything with ``output() -> float`` (fraction of full scale).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

from drivers.sim.clock import SimClock
from drivers.sim.virtual_sample import VirtualSample

DEFAULT_MIN_SEPARATION_DEG = 4.0


class _HasOutput(Protocol):
    def output(self) -> float: ...


class SimWorld:
    """Photocurrent (A) from a sample lit by a lamp and seen by the detector arm.

    Parameters
    ----------
    clock : the shared :class:`SimClock` (kept for consumers that need the time of a reading).
    sample : a virtual sample (``power(phi_i, phi_r, theta, irradiance=, acceptance_deg=)``).
    lamp_output_fn : ``() -> float``, the lamp's true output (fraction of full scale, 0..1).
    angles_fn : ``() -> {"light", "detector", "tilt"}``, true angles in degrees.
    responsivity : detector responsivity, A/W.
    irradiance : irradiance on the sample at full lamp output, perpendicular to the beam (W per
        unit length of the profile's unit, flatland).
    acceptance_deg : the detector's angular acceptance s in phi_r, degrees.
    min_separation_deg : arms closer than this block the beam (signal 0).
    """

    def __init__(
        self,
        clock: SimClock,
        sample: VirtualSample,
        lamp_output_fn: Callable[[], float],
        angles_fn: Callable[[], Mapping[str, float]],
        responsivity: float,
        irradiance: float,
        acceptance_deg: float,
        min_separation_deg: float = DEFAULT_MIN_SEPARATION_DEG,
    ) -> None:
        if not acceptance_deg > 0:
            raise ValueError(f"acceptance_deg must be positive, not {acceptance_deg}")
        if not responsivity >= 0 or not irradiance >= 0:
            raise ValueError("responsivity and irradiance must be >= 0")
        self.clock = clock
        self.sample = sample
        self.lamp_output_fn = lamp_output_fn
        self.angles_fn = angles_fn
        self.responsivity = float(responsivity)
        self.irradiance = float(irradiance)
        self.acceptance_deg = float(acceptance_deg)
        self.min_separation_deg = float(min_separation_deg)

    @classmethod
    def wire(
        cls,
        clock: SimClock,
        sample: VirtualSample,
        lamp: _HasOutput,
        angles_fn: Callable[[], Mapping[str, float]],
        responsivity: float = 0.5,
        irradiance: float = 1e-3,
        acceptance_deg: float = 1.0,
        min_separation_deg: float = DEFAULT_MIN_SEPARATION_DEG,
    ) -> SimWorld:
        """Build from a lamp emulator (anything with ``output()``) and an angles function."""
        return cls(
            clock,
            sample,
            lamp.output,
            angles_fn,
            responsivity,
            irradiance,
            acceptance_deg,
            min_separation_deg,
        )

    def blocked(self, phi_i_deg: float, phi_r_deg: float) -> bool:
        """True when the arms are too close for light to get through (or angles leave (0, 180))."""
        if not (0.0 < phi_i_deg < 180.0 and 0.0 < phi_r_deg < 180.0):
            return True
        return abs(phi_i_deg - phi_r_deg) < self.min_separation_deg

    def power_at(self, phi_i_deg: float, phi_r_deg: float, theta_deg: float = 90.0) -> float:
        """Power (W) into the detector at full lamp output for these true angles."""
        if self.blocked(phi_i_deg, phi_r_deg):
            return 0.0
        p = self.sample.power(
            phi_i_deg,
            phi_r_deg,
            theta_deg,
            irradiance=self.irradiance,
            acceptance_deg=self.acceptance_deg,
        )
        return float(p)

    def signal(self) -> float:
        """Noise-free photocurrent now (A): responsivity · P · lamp output."""
        a = self.angles_fn()
        lamp = float(self.lamp_output_fn())
        if lamp <= 0.0:
            return 0.0
        p = self.power_at(float(a["light"]), float(a["detector"]), float(a.get("tilt", 90.0)))
        return self.responsivity * p * lamp
