"""The replay's controller: open a session (in a worker), its timeline and ▶ Play, a session
still being written followed (SWMR, :class:`app.session.SessionTail`), the Session tab's text
and the recent sessions.

It emits :attr:`ReplayController.shown` with the data as it was after the first k points (the
views show it) and :attr:`ReplayController.opened` with the session read.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QHBoxLayout,
    QLabel,
    QMenu,
    QPlainTextEdit,
    QPushButton,
    QSlider,
    QWidget,
)

from app.gui.rundata import RunData, from_session
from app.gui.tasks import BackgroundTasks
from estimation.errors import InputError

log = logging.getLogger("app.gui")
MAX_RECENT = 8


class ReplayController(QObject):
    """See the module docstring; ``settings``: a QSettings for the recent sessions."""

    shown = Signal(object, bool)  # RunData up to k, whether it is the whole session
    opened = Signal(object)  # the Session read
    decisions = Signal(object)  # the Session, its adaptive decisions grown (followed)
    message = Signal(str, str, str)  # level, title, text

    def __init__(
        self, tasks: BackgroundTasks, settings: Any, parent: QObject | None = None
    ) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.settings = settings
        self.session: Any = None
        self.source: RunData | None = None  # the whole replayed session
        self.tail: Any = None
        self.active = False  # a session is shown (not a live run)
        self.session_text = QPlainTextEdit(readOnly=True)
        self.session_text.setPlaceholderText(
            "File → Open (Ctrl+O), drag a session file (.h5) here, or pick a recent file."
        )
        self.bar = QWidget()
        tl = QHBoxLayout(self.bar)
        tl.setContentsMargins(4, 0, 4, 0)
        self.play_btn = QPushButton("▶ Play")
        self.play_btn.setCheckable(True)
        self.play_btn.toggled.connect(self._toggle_play)
        self.timeline = QSlider(Qt.Orientation.Horizontal)
        self.timeline.setMinimum(0)
        self.timeline.valueChanged.connect(self._timeline_moved)
        self.timeline_label = QLabel("—")
        for w, stretch in ((QLabel("Replay timeline:"), 0), (self.play_btn, 0),
                           (self.timeline, 1), (self.timeline_label, 0)):  # fmt: skip
            tl.addWidget(w, stretch)
        self.bar.setVisible(False)
        self.recent_menu = QMenu("Open &recent")
        self.tail_timer = QTimer(self)
        self.tail_timer.setInterval(300)
        self.tail_timer.timeout.connect(self._poll_tail)
        self.play_timer = QTimer(self)
        self.play_timer.setInterval(50)
        self.play_timer.timeout.connect(self._play_step)
        self.rebuild_recent()

    # ------------------------------------------------------------ state
    def playing(self) -> bool:
        return self.active and self.play_btn.isChecked()

    def status_text(self) -> str:
        """The run bar: "replaying: 40 of 136 stored points" ('' when no session is shown)."""
        if not self.active or self.source is None:
            return ""
        state = "replaying" if self.playing() else "replay"
        return f"{state}: {self.timeline.value()} of {len(self.source)} stored points"

    def stop_play(self) -> int:
        """Stop ▶ Play where it is; the point shown."""
        self.play_btn.setChecked(False)
        return self.timeline.value()

    def leave(self) -> None:
        """A live run takes the views: the replay stops (its tail too) and hides."""
        self.stop_play()
        self._stop_tail()
        self.active = False
        self.source = None
        self.bar.setVisible(False)

    # ------------------------------------------------------------ opening
    def open_session(self, path: str | Path, follow: bool | None = None) -> None:
        """Read a session (in a worker) and replay it; one still being written is followed
        when ``follow`` is None or True."""
        path = str(path)
        from app.session import read_session

        def failed(exc: BaseException) -> None:
            text = str(exc) if isinstance(exc, InputError) else f"{path}: {exc}"
            self.message.emit("error", "Cannot open session", text)

        self.tasks.submit(lambda: read_session(path), lambda s: self.show(s, follow), failed)

    def show(self, session: Any, follow: bool | None = None) -> None:
        self._stop_tail()
        self.session = session
        self.source = from_session(session)
        self.active = True
        self.add_recent(session.path)
        self.bar.setVisible(True)
        self.timeline.blockSignals(True)
        self.timeline.setMaximum(len(self.source))
        self.timeline.setValue(len(self.source))
        self.timeline.blockSignals(False)
        self.session_text.setPlainText(describe_session(session))
        self.opened.emit(session)
        self.decisions.emit(session)
        self.set_shown(len(self.source))
        if not session.closed and follow is not False:
            from app.session import SessionTail

            try:
                self.tail = SessionTail(session.path)
                self.tail.poll()  # skip what read_session already gave
                self.tail.poll_decisions()
                self.tail_timer.start()
                log.info("following %s while it is written", session.path)
            except InputError as exc:
                self.message.emit("warning", "Cannot follow session", str(exc))
        log.info("opened %s: %d points", session.path, len(self.source))

    def describe(self, path: Path | None) -> None:
        """The Session tab describes the session at ``path`` (read in a worker)."""
        if path is None or not Path(path).exists():
            return
        from app.session import read_session

        self.tasks.submit(
            lambda: read_session(path),
            lambda s: self.session_text.setPlainText(describe_session(s)),
            lambda e: log.warning("session %s: %s", path, e),
        )

    # ------------------------------------------------------------ following, timeline
    def _stop_tail(self) -> None:
        self.tail_timer.stop()
        if self.tail is not None:
            try:
                self.tail.close()
            except Exception:
                pass
            self.tail = None

    def _poll_tail(self) -> None:
        if self.tail is None or self.source is None:
            return
        try:
            pts = self.tail.poll()
            decisions = self.tail.poll_decisions()
        except Exception as exc:
            self.message.emit("warning", "Session follow stopped", f"{self.tail.path}: {exc}")
            self._stop_tail()
            return
        if decisions is not None and self.session is not None:
            # the whole table again: a batch written across two polls is then one batch
            self.session.decisions = decisions
            self.decisions.emit(self.session)
        if len(pts) == 0:
            return
        at_end = self.timeline.value() == self.timeline.maximum()
        self.source.add_session_points(pts)
        self.timeline.blockSignals(True)
        self.timeline.setMaximum(len(self.source))
        if at_end:
            self.timeline.setValue(len(self.source))
        self.timeline.blockSignals(False)
        if at_end:
            self.set_shown(len(self.source))

    def _timeline_moved(self, value: int) -> None:
        if self.active and self.source is not None:
            self.set_shown(value)

    def set_shown(self, n: int) -> None:
        """Show the session as it was after its first ``n`` points."""
        src = self.source
        whole = n >= len(src)
        when = ""
        if self.session is not None and n > 0 and len(self.session.points) >= n:
            t = float(self.session.points["time"][n - 1])
            when = time.strftime(" — %Y-%m-%d %H:%M:%S", time.localtime(t)) if t > 0 else ""
        self.timeline_label.setText(f"point {n} of {len(src.rows)}{when}")
        self.shown.emit(src if whole else src.upto(n), whole)

    def _toggle_play(self, on: bool) -> None:
        if on:
            if self.timeline.value() >= self.timeline.maximum():
                self.timeline.setValue(0)
            self.play_btn.setText("❚❚ Pause")
            self.play_timer.start()
        else:
            self.play_btn.setText("▶ Play")
            self.play_timer.stop()

    def _play_step(self) -> None:
        step = max(1, self.timeline.maximum() // 100)
        v = min(self.timeline.value() + step, self.timeline.maximum())
        self.timeline.setValue(v)
        if v >= self.timeline.maximum():
            self.play_btn.setChecked(False)

    # ------------------------------------------------------------ recent sessions
    def recent_files(self) -> list[str]:
        v = self.settings.value("sessions/recent", [])
        if isinstance(v, str):
            v = [v]
        return [str(x) for x in (v or [])]

    def add_recent(self, path: str | Path) -> None:
        path = str(Path(path).resolve())  # a relative path means nothing once the folder changes
        files = [path] + [p for p in self.recent_files() if p != path]
        self.settings.setValue("sessions/recent", files[:MAX_RECENT])
        self.rebuild_recent()

    def rebuild_recent(self) -> None:
        self.recent_menu.clear()
        files = self.recent_files()
        for p in files:
            a = self.recent_menu.addAction(p)
            a.triggered.connect(lambda _=False, path=p: self.open_session(path))
        self.recent_menu.setEnabled(bool(files))

    def close(self) -> None:
        self.play_timer.stop()
        self._stop_tail()


def describe_session(s: Any) -> str:
    """A text summary of a :class:`app.session.Session` for the Session tab."""
    reach = (getattr(s, "planned", None) or {}).get("reachable")
    reachable = f", {int(reach.sum())} reachable" if reach is not None else ""
    lines = [
        f"file: {s.path}",
        f"format version: {s.format_version}; written by {s.program_name} {s.program_version}",
        f"plan: {s.plan_name} ({s.planned_count} points planned{reachable}, step "
        f"{s.step_deg:g} deg, planes {', '.join(f'{t:g}' for t in s.thetas_deg)})",
        f"started: {s.start_time}; ended: {s.end_time or '—'}",
        f"status: {s.exit_status}" + (f" — {s.exit_reason}" if s.exit_reason else ""),
        f"points stored: {len(s.points)}; estimates stored: {len(s.estimates)}",
        f"calibration: {', '.join(s.calibration) or 'none'}",
    ]
    if s.sample:
        lines.append("sample: " + ", ".join(f"{k}={v}" for k, v in s.sample.items()))
    if s.metadata:
        lines.append("metadata: " + ", ".join(f"{k}={v}" for k, v in s.metadata.items()))
    if s.notes:
        lines.append("problems met while reading: " + "; ".join(s.notes))
    lines.append("")
    lines.append("log:")
    for t, level, msg in s.log[-200:]:
        stamp = time.strftime("%H:%M:%S", time.localtime(t)) if math.isfinite(t) else "?"
        lines.append(f"  {stamp} {level:7s} {msg}")
    return "\n".join(lines)
