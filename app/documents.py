"""The document stream of a run (in the spirit of Bluesky's event model).

One run emits, in order: one :class:`StartDoc`; per measured point one :class:`PointDoc`;
:class:`LogDoc` lines, :class:`EstimateDoc` (live estimates) and, for an adaptive plan,
:class:`DecisionDoc` (each batch chosen, before it is measured) in between; one :class:`StopDoc`.
Every document carries the run's ``uid`` and a sequence number ``seq`` (0, 1, … within the run).
Live runs and replays of a session produce the same documents, so consumers do not know which
one they see. Times are Unix epoch seconds; angles degrees; currents amperes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

ExitStatus = Literal["success", "aborted", "failed"]

#: Point status codes (stored as int8 in the session file).
STATUS_OK = 0
STATUS_OVERFLOW = 1  # a detector sample overflowed its range: the value must not be used
STATUS_NAMES = {STATUS_OK: "ok", STATUS_OVERFLOW: "overflow"}


@dataclass(frozen=True)
class StartDoc:
    """Beginning of a run: the plan (TOML text and name), the config snapshot (TOML text),
    free-form metadata (sample, operator, …), the planned point count and whether it resumes."""

    uid: str
    seq: int
    time: float
    plan_name: str
    plan_toml: str
    config_toml: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    planned: int = 0
    to_do: int = 0
    resumed: bool = False
    kind: Literal["start"] = "start"


@dataclass(frozen=True)
class PointDoc:
    """One measured point.

    ``commanded``/``measured``: axis → degrees (``tilt``, ``light``, ``detector``);
    ``signal_a``: raw mean detector current (A), ``std_a`` its standard deviation, ``n`` samples;
    ``dark_a``: the dark current subtracted in ``net_a`` = ``signal_a`` − ``dark_a``;
    ``lamp_output``: lamp output fraction when read; ``status``: STATUS_* code (an overflowed
    reading has ``signal_a`` NaN and STATUS_OVERFLOW); ``range_a``: the detector's fixed current
    range for the reading (A; NaN: auto range or not recorded);
    ``brdf`` (1/rad) and ``visible`` (V) stay NaN until a calibration converts them.
    """

    uid: str
    seq: int
    time: float
    plan_index: int
    theta_deg: float
    commanded: dict[str, float]
    measured: dict[str, float]
    signal_a: float
    std_a: float
    n: int
    dark_a: float
    lamp_output: float
    status: int = STATUS_OK
    brdf: float = math.nan
    visible: float = math.nan
    range_a: float = math.nan
    kind: Literal["point"] = "point"

    @property
    def net_a(self) -> float:
        return self.signal_a - self.dark_a

    @property
    def phi_i_deg(self) -> float:
        return self.commanded["light"]

    @property
    def phi_r_deg(self) -> float:
        return self.commanded["detector"]


@dataclass(frozen=True)
class EstimateDoc:
    """A live estimate made after ``point_count`` points: one profile (x, z vertex lists, the
    profile's length unit) per plane ``theta_deg``, with its BRDF residual (RMS, input units)."""

    uid: str
    seq: int
    time: float
    point_count: int
    theta_deg: float
    x: tuple[float, ...]
    z: tuple[float, ...]
    residual_rms: float = math.nan
    kind: Literal["estimate"] = "estimate"


@dataclass(frozen=True)
class DecisionDoc:
    """An adaptive plan's batch (app/plans/adaptive.py): its rows (``Decision``: batch, plan
    index — −1 for a plane-done or stop row —, angles, reason, worst vertex uncertainty), sent
    before the batch is measured; ``uncertainty``: the worst vertex uncertainty now (fraction of
    the width, NaN before the first estimate); ``projected_s``: the projected time to the stop
    (s); ``stop_reason``: set on the last batch."""

    uid: str
    seq: int
    time: float
    batch: int
    rows: tuple[Any, ...]
    uncertainty: float = math.nan
    projected_s: float = math.nan
    stop_reason: str = ""
    kind: Literal["decision"] = "decision"


@dataclass(frozen=True)
class LogDoc:
    """One log line: ``level`` is ``info``, ``warning`` or ``error``."""

    uid: str
    seq: int
    time: float
    message: str
    level: str = "info"
    kind: Literal["log"] = "log"


@dataclass(frozen=True)
class StopDoc:
    """End of a run: exit status, one-line reason (empty on success), points measured."""

    uid: str
    seq: int
    time: float
    exit_status: ExitStatus
    reason: str = ""
    points: int = 0
    kind: Literal["stop"] = "stop"


Document = StartDoc | PointDoc | EstimateDoc | DecisionDoc | LogDoc | StopDoc


class DocumentRouter:
    """Base of every document consumer (Bluesky's ``DocumentRouter``): calling it with a
    document calls the method named for its kind — :meth:`start`, :meth:`point`,
    :meth:`estimate`, :meth:`decision`, :meth:`log`, :meth:`stop` — which do nothing unless a
    subclass overrides them. A consumer subscribes the instance itself (it is a callable).
    """

    def __call__(self, doc: Document) -> None:
        getattr(self, doc.kind)(doc)

    def start(self, doc: StartDoc) -> None:
        """The run begins (the plan, the configuration, how many points are to be measured)."""

    def point(self, doc: PointDoc) -> None:
        """One measured point."""

    def estimate(self, doc: EstimateDoc) -> None:
        """A live estimate."""

    def decision(self, doc: DecisionDoc) -> None:
        """An adaptive plan's batch, announced before it is measured."""

    def log(self, doc: LogDoc) -> None:
        """A line for the operator."""

    def stop(self, doc: StopDoc) -> None:
        """The run ended."""
