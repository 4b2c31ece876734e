"""Typed device interfaces that the run engine talks to (in the spirit of ophyd-async).

Every driver speaks degrees and physical units; counts and registers stay inside it. Real and
emulated hardware are reached through the same classes: an emulator is a device on the far side of
a real port or socket, never a different code path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

from drivers.errors import DeviceError

#: the fastest serial line rate a config may name (baud): 12 Mbaud covers every USB-serial
#: adapter; a larger number is a typo that would reach the OS as an invalid rate
MAX_SERIAL_BAUD = 12_000_000


@dataclass(frozen=True)
class AxisState:
    """One axis as read back: angle in degrees (sample frame), moving flag, hardware error bits."""

    position_deg: float
    moving: bool
    hardware_error: int = 0


@runtime_checkable
class Goniometer(Protocol):
    """The light arm (``light``, phi_i), the detector arm (``detector``, phi_r), the sample
    ``tilt`` (plane theta) and optionally ``azimuth``. Angles in degrees, docs/conventions.md §1."""

    axes: tuple[str, ...]

    def check_move(self, targets: Mapping[str, float]) -> None:
        """Raise :class:`drivers.errors.LimitError` if the move from the present position to
        ``targets`` would break a soft limit or the arm separation anywhere along its path."""

    def move(
        self, targets: Mapping[str, float], timeout_s: float | None = None
    ) -> dict[str, float]:
        """Start all axes together, wait for arrival, return the measured angles (degrees)."""

    def positions(self) -> dict[str, float]:
        """Present angles of all axes (degrees), read together."""

    def stop(self) -> None:
        """Emergency stop: halt motion where it is, torque stays on."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class LampStatus:
    """Light source state: on, ready (warmed up and stable), output (fraction of full scale)."""

    on: bool
    ready: bool
    output: float
    interlock_open: bool = False
    fault: bool = False


def lamp_problem(st: LampStatus, *, need_ready: bool = True) -> str:
    """What is wrong with a lamp state, '' when nothing: a fault, an open interlock, off, or
    (``need_ready``) not ready. The one judgement of lamp readiness (engine, calibration,
    driver)."""
    if st.fault:
        return "controller reports a fault"
    if st.interlock_open:
        return "safety interlock is open"
    if not st.on:
        return "lamp is off"
    if need_ready and not st.ready:
        return "lamp is not ready"
    return ""


def check_lamp(st: LampStatus, when: str, *, need_ready: bool = True) -> None:
    """Raise a lamp :class:`DeviceError` naming :func:`lamp_problem` and ``when`` (e.g.
    ``"after warm-up"``), or return."""
    problem = lamp_problem(st, need_ready=need_ready)
    if problem:
        raise DeviceError("lamp", f"{problem} {when}")


@runtime_checkable
class LightSource(Protocol):
    def on(self, intensity: float = 1.0) -> None: ...

    def off(self) -> None: ...

    def wait_ready(self, timeout_s: float) -> LampStatus: ...

    def status(self) -> LampStatus: ...

    def close(self) -> None:
        """Switch the lamp off and release the connection."""


@dataclass(frozen=True)
class Reading:
    """A detector reading: mean signal (A), its standard deviation, samples averaged, and whether
    any sample overflowed its range (an overflowed reading is never silently used), and the fixed
    current range it was taken in (A; NaN: auto range), stored per point."""

    value: float
    std: float
    n: int
    overflow: bool = False
    range_a: float = math.nan


@runtime_checkable
class Detector(Protocol):
    def configure(self, nplc: float | None = None, auto_range: bool | None = None) -> None: ...

    def read(self, n_average: int = 1) -> Reading: ...

    def close(self) -> None: ...


@runtime_checkable
class ServoDiagnostics(Protocol):
    """A goniometer whose servos report hardware errors and switch torque (the Dynamixel one)."""

    torque_enabled: bool | None

    def hardware_errors(self) -> dict[str, int]: ...

    def torque(self, on: bool) -> None: ...


@dataclass(frozen=True)
class Artefact:
    """A calibration artefact to put in the beam: ``standard`` (diffuse, reflectance ``rho``,
    ``width``) or ``mirror`` (flat, ``beam_divergence_deg``, refractive index ``ior``)."""

    kind: Literal["standard", "mirror"]
    rho: float = 1.0
    width: float = 1.0
    beam_divergence_deg: float = 0.0
    ior: Any = None


Prompt = Callable[[str], None]


@runtime_checkable
class SampleChanger(Protocol):
    """Puts a calibration artefact in the beam and the sample back: the operator on hardware
    (:class:`OperatorSampleChanger`), the simulator's own in ``drivers/sim/``."""

    def place(self, artefact: Artefact, message: str, prompt: Prompt | None = None) -> None:
        """Put ``artefact`` in the beam (``message`` says what to the operator)."""

    def restore(self) -> None:
        """Put the sample under test back (after a calibration)."""


class OperatorSampleChanger:
    """Hardware: the operator places the artefact when ``prompt(message)`` asks; without a
    prompt that is bad input (nobody to ask)."""

    def place(self, artefact: Artefact, message: str, prompt: Prompt | None = None) -> None:
        if prompt is None:
            from common.errors import InputError

            raise InputError(f"calibration needs an operator: {message} (no prompt was given)")
        prompt(message)

    def restore(self) -> None:
        """The operator puts the sample back when the next run asks for it: nothing to do."""
