"""The Calibration tab: a guided dark → mirror-zero → reference sequence, with the records.

Each step is the calibration service's (:mod:`app.run.calibrations`, as ``microbrdf calibrate``
and a run's preparation: the stored dark and mirror zero reused), run by the engine
(:mod:`app.run.procedure`: documents, pause, abort, safe stop).
:class:`app.gui.calibration_controller.CalibrationController` runs each step in a worker thread
and hands the result (a
:class:`calibration.records.CalibrationRecord`) to :meth:`CalibrationPanel.show_record`. The
table lists the stored records of the connected instrument, newest first, with their dates.
"""

from __future__ import annotations

from typing import Any

from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

STEPS = (
    ("dark", "1. Dark", "run_dark", "lamp off (or beam blocked): the detector's dark current"),
    (
        "mirror_zero",
        "2. Mirror zero",
        "run_mirror_zero",
        "a flat mirror: the arms' zero errors from the specular peak",
    ),
    (
        "reference",
        "3. Reference",
        "run_reference",
        "a reference standard in the beam: the instrument constant K (corrected by the zero)",
    ),
)  # the order of app.run.procedure.SEQUENCE, as `microbrdf calibrate all`


class CalibrationPanel(QWidget):
    """Guided calibration; emits :attr:`step_requested` with the step kind."""

    step_requested = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.state = QLabel()
        self.state.setWordWrap(True)
        box = QGroupBox("Sequence")
        v = QVBoxLayout(box)
        self.buttons: dict[str, QPushButton] = {}
        self.results: dict[str, QLabel] = {}
        for kind, title, _fn, what in STEPS:
            row = QHBoxLayout()
            b = QPushButton(title)
            b.setMinimumWidth(140)
            b.clicked.connect(lambda _=False, k=kind: self.step_requested.emit(k))
            self.buttons[kind] = b
            res = QLabel(what)
            res.setWordWrap(True)
            self.results[kind] = res
            row.addWidget(b)
            row.addWidget(res, 1)
            v.addLayout(row)
        self.table = QTableWidget(0, 4)
        self.table.setHorizontalHeaderLabels(["kind", "date (UTC)", "instrument", "values"])
        self.table.horizontalHeader().setStretchLastSection(True)
        self.detail = QPlainTextEdit(readOnly=True)
        self.detail.setMaximumHeight(120)
        self.detail.setPlaceholderText("Pick a record in the table: all its values.")
        self._records: list[Any] = []
        self.table.currentCellChanged.connect(lambda row, *_: self._show_detail(row))
        lay = QVBoxLayout(self)
        lay.addWidget(self.state)
        lay.addWidget(box)
        lay.addWidget(QLabel("Stored calibration records:"))
        lay.addWidget(self.table, 1)
        lay.addWidget(self.detail)
        self.set_enabled(False)

    def set_enabled(self, connected: bool, busy: bool = False) -> None:
        if not connected:
            self.state.setText("Connect an instrument to calibrate it.")
        else:
            self.state.setText("Run the steps in order; each result is stored with its date.")
        for b in self.buttons.values():
            b.setEnabled(connected and not busy)

    def show_record(self, kind: str, rec: Any) -> None:
        lines = rec.summary()
        self.results[kind].setText(f"<b>done {rec.created}</b>: " + "; ".join(lines[:4]))

    def show_failure(self, kind: str, text: str) -> None:
        self.results[kind].setText(f'<span style="color:#c00000">failed: {text}</span>')

    def show_records(self, records: list[Any]) -> None:
        recs = self._records = sorted(records, key=lambda r: r.created, reverse=True)
        self.table.setRowCount(len(recs))
        for i, r in enumerate(recs):
            vals = "; ".join(r.summary()[:3])
            for j, text in enumerate((r.kind, r.created, r.instrument, vals)):
                self.table.setItem(i, j, QTableWidgetItem(str(text)))
        self.table.resizeColumnsToContents()

    def _show_detail(self, row: int) -> None:
        if 0 <= row < len(self._records):
            r = self._records[row]
            self.detail.setPlainText(
                "\n".join([f"{r.kind} of {r.instrument}, {r.created}", *r.summary()])
            )
