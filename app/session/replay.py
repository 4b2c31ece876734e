"""Replay a session: its stored points as the same document stream a live run produces.

:class:`SessionReplay` reads a session and sends a start document, one point document per stored
point (in measuring order, with the stored BRDF and V), the stored log lines, and a stop document
with the stored exit status to its subscribers — the same consumers as live (progress, the live
estimator, views). It also offers :meth:`publish_estimate`, so a :class:`LiveEstimator` attached
to a replay publishes into the replayed stream as it would into the engine's.

``rate``: playback speed relative to the recorded times (2.0 = twice as fast; None or 0: as fast
as possible).
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from app.documents import (
    DecisionDoc,
    Document,
    EstimateDoc,
    LogDoc,
    PointDoc,
    StartDoc,
    StopDoc,
)
from app.session import read_session
from app.session.reader import Session

Subscriber = Callable[[Document], object]


class SessionReplay:
    """See the module docstring."""

    def __init__(self, session: Session | str | Path, rate: float | None = None) -> None:
        self.session = session if isinstance(session, Session) else read_session(session)
        self.rate = rate if rate and rate > 0 and math.isfinite(rate) else None
        self.uid = uuid.uuid4().hex
        self._subs: list[Subscriber] = []
        self._seq = 0
        self.stopped = False

    def subscribe(self, callback: Subscriber) -> None:
        self._subs.append(callback)

    def _next(self) -> int:
        s = self._seq
        self._seq += 1
        return s

    def _emit(self, doc: Document) -> None:
        for cb in list(self._subs):
            cb(doc)

    def publish_estimate(
        self, point_count: int, theta_deg: float, x, z, residual_rms: float = math.nan
    ) -> None:
        """As :meth:`app.engine.RunEngine.publish_estimate`."""
        if self.stopped:
            return
        self._emit(
            EstimateDoc(
                self.uid, self._next(), time.time(), int(point_count), float(theta_deg),
                tuple(map(float, x)), tuple(map(float, z)), float(residual_rms),
            )
        )  # fmt: skip

    def run(self, before_stop: Callable[[], None] | None = None) -> StopDoc:
        """Send the whole stream; ``before_stop`` runs after the last point (e.g. a final live
        estimate) and before the stop document. Returns the stop document."""
        s = self.session
        pts = s.points
        t_start = float(pts["time"][0]) if len(pts) else time.time()
        self._emit(
            StartDoc(
                self.uid, self._next(), t_start, s.plan_name, s.plan_toml, s.config_toml,
                dict(s.metadata), planned=s.planned_count, to_do=len(pts), resumed=False,
            )
        )  # fmt: skip
        logs = sorted(s.log)
        batches = _decision_batches(s)
        k = b = 0
        wall0 = time.monotonic()
        for row in pts:
            t = float(row["time"])
            while b < len(batches) and (
                batches[b][0] <= t or int(row["plan_index"]) in batches[b][2]
            ):
                self._emit(self._decision_doc(batches[b]))
                b += 1
            while k < len(logs) and logs[k][0] <= t:
                self._emit(LogDoc(self.uid, self._next(), logs[k][0], logs[k][2], logs[k][1]))
                k += 1
            if self.rate is not None:
                due = wall0 + (t - t_start) / self.rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self._emit(_point_doc(self.uid, self._next(), row))
        for batch in batches[b:]:
            self._emit(self._decision_doc(batch))
        for t, level, msg in logs[k:]:
            self._emit(LogDoc(self.uid, self._next(), t, msg, level))
        if before_stop is not None:
            before_stop()
        status = s.exit_status if s.exit_status in ("success", "aborted", "failed") else "failed"
        reason = s.exit_reason if s.closed else (s.exit_reason or "session was not closed")
        stop = StopDoc(self.uid, self._next(), time.time(), status, reason, len(pts))  # type: ignore[arg-type]
        self.stopped = True
        self._emit(stop)
        return stop

    def _decision_doc(self, batch: tuple) -> DecisionDoc:
        t, rows, _ = batch
        stop = next((r.reason for r in rows if r.reason.startswith("stop")), "")
        worst = [r.uncertainty for r in rows if math.isfinite(r.uncertainty)]
        return DecisionDoc(
            self.uid, self._next(), t, rows[0].batch, tuple(rows),
            max(worst) if worst else math.nan, math.nan, stop,
        )  # fmt: skip


def _decision_batches(s: Session) -> list[tuple[float, list, set[int]]]:
    """The session's adaptive decisions grouped by batch: (time, rows, plan indices)."""
    if s.decisions is None or not len(s.decisions):
        return []
    from app.plans.adaptive import decisions_from_table

    rows = decisions_from_table(s.decisions)
    out: list[tuple[float, list, set[int]]] = []
    for r, t in zip(rows, s.decisions["time"], strict=True):
        if not out or out[-1][1][0].batch != r.batch:
            out.append((float(t), [], set()))
        out[-1][1].append(r)
        if r.index >= 0:
            out[-1][2].add(r.index)
    return out


def _point_doc(uid: str, seq: int, row) -> PointDoc:
    def f(name: str) -> float:
        return float(row[name])

    return PointDoc(
        uid,
        seq,
        f("time"),
        int(row["plan_index"]),
        f("theta"),
        {"tilt": f("theta"), "light": f("phi_i"), "detector": f("phi_r")},
        {
            "tilt": f("theta_measured"),
            "light": f("phi_i_measured"),
            "detector": f("phi_r_measured"),
        },
        f("signal"),
        f("signal_std"),
        int(row["n_average"]),
        f("dark"),
        f("lamp_output"),
        int(row["status"]),
        f("brdf"),
        f("V"),
        range_a=f("range"),
    )
