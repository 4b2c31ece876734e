"""The messages a plan yields to the run engine (in the spirit of Bluesky's ``Msg``).

A *plan* is a generator of these messages; :class:`app.engine.RunEngine` iterates it, carries
out each message on the devices and sends the result back as the value of the ``yield``
(``reading = yield Measure(point)``). The engine knows no plan: the raster
(:mod:`app.plans.raster`), the adaptive plan (:mod:`app.plans.adaptive`), the calibration
procedures and the device commands (:mod:`app.run.procedure`, :mod:`app.run.commands`) are all
plans made of the messages below, so pause, resume, Abort and EMERGENCY STOP act the same way
in every one of them: between any two messages, and inside the long ones (a move, a settle
wait, a lamp warm-up, a procedure's device commands).

What a plan returns (``return value`` of the generator) is the engine's :attr:`result`.
Angles in degrees, times in seconds, currents in amperes.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from app.plans.model import PlanPoint


@dataclass(frozen=True)
class Msg:
    """Base of every message (the engine dispatches on the subclass)."""


@dataclass(frozen=True)
class Open(Msg):
    """Open the run: the start document. ``plan_toml``: the plan as TOML text; ``planned``:
    the plan's point count; ``to_do``: the points this run expects to measure; ``resumed``:
    it continues a session. The engine adds the config snapshot and the metadata of its
    settings. Returns None."""

    plan_name: str
    plan_toml: str = ""
    planned: int = 0
    to_do: int = 0
    resumed: bool = False


@dataclass(frozen=True)
class Route(Msg):
    """The points the plan will measure next, in order (the progress bar's total and its
    motion-model ETA): they replace whatever was announced and not yet measured.
    ``projected``: called by the progress bar, the points still to measure until the plan's
    end as the plan projects them now (None: exactly the route). Returns None."""

    points: Sequence[PlanPoint]
    projected: Callable[[], int] | None = None


@dataclass(frozen=True)
class Axes(Msg):
    """Returns the goniometer's axis names (a tuple of str)."""


@dataclass(frozen=True)
class Positions(Msg):
    """Returns the goniometer's present angles (axis → deg), or None when they cannot be
    read (the next move shows the fault again)."""


@dataclass(frozen=True)
class Elapsed(Msg):
    """Returns the wall-clock seconds since the engine started (pauses included)."""


@dataclass(frozen=True)
class LampUp(Msg):
    """Switch the lamp on at ``intensity`` (fraction) and wait until it is ready (at most
    ``timeout_s``); an abort meanwhile switches it off at once. Returns the lamp status."""

    intensity: float
    timeout_s: float


@dataclass(frozen=True)
class Move(Msg):
    """Move the goniometer to ``targets`` (axis → deg; ``timeout_s``: None = the driver's);
    an abort or an emergency stop cuts it short. Returns the measured angles."""

    targets: Mapping[str, float]
    timeout_s: float | None = None


@dataclass(frozen=True)
class Settle(Msg):
    """Wait ``seconds`` (the engine's settle wait: a simulated clock's, or a wall-clock wait
    that an abort cuts short). Returns None."""

    seconds: float


@dataclass(frozen=True)
class Measure(Msg):
    """One point: move to it, settle, read the detector, check the lamp and publish the point
    document (stored by the critical subscribers first; not published once an abort was given).
    Returns the point document as published (after the engine's point transform)."""

    point: PlanPoint


@dataclass(frozen=True)
class Checkpoint(Msg):
    """A point boundary: a pause holds here, an abort ends the plan here. (The engine passes
    one before every message as well.) Returns None."""


@dataclass(frozen=True)
class Log(Msg):
    """A line for the operator (``level``: info, warning or error). Returns None."""

    message: str
    level: str = "info"


@dataclass(frozen=True)
class Decide(Msg):
    """Publish a decision document: an adaptive plan's ``batch`` of ``rows``, before it is
    measured (see :class:`app.documents.DecisionDoc` for the fields). Returns None."""

    batch: int
    rows: tuple[Any, ...]
    uncertainty: float = float("nan")
    projected_s: float = float("nan")
    stop_reason: str = ""


@dataclass(frozen=True)
class Estimate(Msg):
    """Publish an estimate document: a profile (x, z vertex lists) of plane ``theta_deg``
    made after ``point_count`` points, with its BRDF residual. Returns None."""

    point_count: int
    theta_deg: float
    x: tuple[float, ...]
    z: tuple[float, ...]
    residual_rms: float = float("nan")


@dataclass(frozen=True)
class Call(Msg):
    """Run a blocking step ``fn(devices)`` on the engine's thread (a calibration procedure, a
    device command). ``devices`` is the engine's :class:`app.engine.CheckedDevices`: its
    goniometer, lamp and detector whose commands pass the engine's checkpoint first (a pause
    holds there, an abort ends the step), its moves and lamp warm-ups cut short by an abort,
    and its ``sleep`` the engine's settle wait. An exception of ``fn`` is kept as the engine's
    :attr:`error`, and its first line is the stop reason. Returns what ``fn`` returns."""

    fn: Callable[[Any], Any]


@dataclass(frozen=True)
class Close(Msg):
    """The plan's normal end on the devices: the lamp off (read back), then the arms parked
    when ``park`` (None: the settings' ``park_on_success``). Returns None."""

    park: bool | None = None


#: What a plan is: a generator of messages, sent each message's result, returning its result.
PlanGenerator = Generator[Msg, Any, Any]
