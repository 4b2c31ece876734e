"""A document-stream consumer that shows a run on the terminal: a rich progress bar with ETA,
warnings and errors printed above it, one line per live estimate. Used by ``acquire`` (live)
and ``replay`` (stored), so both look the same.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from app.documents import (
    DecisionDoc,
    Document,
    DocumentRouter,
    EstimateDoc,
    LogDoc,
    PointDoc,
    StartDoc,
    StopDoc,
)
from app.plans.check import format_duration


class ProgressConsumer(DocumentRouter):
    """``eta``: a function giving the remaining seconds (the engine's motion-model ETA); None:
    from the pace so far. ``enabled`` False: no bar, only the printed lines."""

    def __init__(self, eta: Callable[[], float] | None = None, enabled: bool = True) -> None:
        self.eta = eta
        self.console = Console(stderr=True, highlight=False)
        self.enabled = enabled and self.console.is_terminal
        self._progress: Progress | None = None
        self._task = None
        self._lock = threading.Lock()
        self.total = 0
        self.done = 0
        self.estimates = 0
        self.decisions = 0
        self._t0 = time.monotonic()
        self._last_eta = 0.0

    def __enter__(self) -> ProgressConsumer:
        if self.enabled:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("ETA {task.fields[eta]}"),
                console=self.console,
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task("measuring", total=None, eta="?")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def note(self, message: str) -> None:
        """Print a line above the bar."""
        if self._progress is not None:
            self._progress.console.print(message, markup=False)
        else:
            print(message, file=sys.stderr, flush=True)

    def _eta_s(self) -> float:
        if self.eta is not None:
            try:
                return float(self.eta())
            except Exception:  # noqa: BLE001 - a display must not fail the run
                pass
        el = time.monotonic() - self._t0
        return el / self.done * (self.total - self.done) if self.done else 0.0

    def __call__(self, doc: Document) -> None:
        with self._lock:
            super().__call__(doc)

    def start(self, doc: StartDoc) -> None:
        self.total = doc.to_do
        self.done = 0
        self._t0 = time.monotonic()
        if self._progress is not None:
            self._progress.update(self._task, total=doc.to_do, completed=0)
        if doc.resumed:
            self.note(f"resuming: {doc.to_do} of {doc.planned} points still to measure")

    def point(self, doc: PointDoc) -> None:
        self.done += 1
        now = time.monotonic()
        if self._progress is not None and (now - self._last_eta > 0.2 or self.done == self.total):
            self._last_eta = now
            self._progress.update(
                self._task, completed=self.done, eta=format_duration(self._eta_s())
            )
        elif self._progress is not None:
            self._progress.update(self._task, completed=self.done)

    def log(self, doc: LogDoc) -> None:
        if doc.level in ("warning", "error"):
            self.note(f"{doc.level}: {doc.message}")

    def estimate(self, doc: EstimateDoc) -> None:
        self.estimates += 1
        rms = (
            "" if doc.residual_rms != doc.residual_rms else f", residual rms {doc.residual_rms:.3g}"
        )
        self.note(
            f"live estimate after {doc.point_count} points (theta {doc.theta_deg:g}): "
            f"{max(len(doc.x) - 1, 0)} facets{rms}"
        )

    def decision(self, doc: DecisionDoc) -> None:
        self.decisions += 1
        n = sum(1 for r in doc.rows if r.index >= 0)
        kinds: dict[str, int] = {}
        for r in doc.rows:
            if r.index >= 0:
                key = r.reason.split(":")[0].split(" h=")[0].split(" (")[0]
                kinds[key] = kinds.get(key, 0) + 1
        what = ", ".join(f"{v} {k}" for k, v in kinds.items())
        unc = doc.uncertainty
        line = f"adaptive batch {doc.batch}: {n} points" + (f" ({what})" if what else "")
        if unc == unc:
            line += f"; worst vertex uncertainty {100 * unc:.2f} % of the width"
        if doc.projected_s == doc.projected_s and not doc.stop_reason:
            line += f"; projected to stop in {format_duration(doc.projected_s)}"
        self.note(line)
        for r in doc.rows:
            if r.index < 0:
                self.note(f"adaptive: {r.reason}")
        if self._progress is not None and n:
            self.total = max(self.total, self.done + n)
            self._progress.update(self._task, total=self.total)

    def stop(self, doc: StopDoc) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=self.done, eta="0 s")
