"""The adaptive plan's live panel (issue 16): the decisions as they come, the worst vertex
uncertainty against the target, and the projected time to the stop.

Fed by the engine's :class:`app.documents.DecisionDoc` documents, which the window's
:class:`app.gui.link.DocumentBridge` delivers in the GUI thread (a queued Qt signal): a
batch is a handful of documents a minute, so :meth:`AdaptivePanel.add_doc` updates the widgets
at once (a few labels and one tree item; nothing blocks). A replayed session's decision table
(``/entry/adaptive``) goes through :meth:`AdaptivePanel.show_table`.

Units: uncertainties are fractions of the profile width, shown in %; times in seconds, shown
as ``format_duration``.
"""

from __future__ import annotations

import math
import re
import textwrap
from collections.abc import Sequence
from typing import Any

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (
    QFrame,
    QGridLayout,
    QLabel,
    QProgressBar,
    QTreeWidget,
    QTreeWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.plans import format_duration

#: Characters per line of a reason in the tree (wrapped there, never elided; the whole reason
#: is also the item's tooltip).
WRAP = 30
#: Tree items kept (the oldest batches go first; a run has tens of batches).
MAX_BATCHES = 500


def reason_kind(reason: str) -> str:
    """The rule of a decision's reason, without its numbers: "survey", "sweep",
    "edge bisect", "disagreement of joins", "vertex uncertainty", "model edge", …"""
    head = reason.split(":")[0].split(" h=")[0].split(" (")[0].split(" between")[0]
    return head.strip() or reason


class AdaptivePanel(QWidget):
    """The decisions of an adaptive run: per batch its points, grouped by the reason (the
    rule), with one full reason each (wrapped; unwrapped in the item's ``UserRole`` data and
    tooltip); plane-done and stop rows as they are; above, the worst
    vertex uncertainty against the target, the points decided and the projected time to stop.
    """

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.target = math.nan
        self.candidates = 0
        self.points_decided = 0
        self.batches = 0
        self.uncertainty = math.nan
        self.projected_s = math.nan
        self.stop_reason = ""
        self.planes_done: list[str] = []

        title = QLabel("<b>Adaptive plan</b> — what is measured, and why")
        self.uncertainty_label = QLabel("worst vertex uncertainty: — (no estimate yet)")
        self.uncertainty_bar = QProgressBar()
        self.uncertainty_bar.setRange(0, 1000)
        self.uncertainty_bar.setTextVisible(False)
        self.uncertainty_bar.setMaximumHeight(10)
        self.uncertainty_bar.setToolTip(
            "the target over the worst vertex uncertainty: full when the target is reached"
        )
        self.points_label = QLabel("points decided: 0")
        self.projected_label = QLabel("projected time to stop: —")
        self.status_label = QLabel("")
        self.status_label.setWordWrap(True)
        self.status_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)

        head = QGridLayout()
        head.setContentsMargins(0, 0, 0, 0)
        head.addWidget(title, 0, 0, 1, 2)
        head.addWidget(self.uncertainty_label, 1, 0, 1, 2)
        head.addWidget(self.uncertainty_bar, 2, 0, 1, 2)
        head.addWidget(self.points_label, 3, 0, 1, 2)
        head.addWidget(self.projected_label, 4, 0, 1, 2)
        for lab in (title, self.uncertainty_label, self.points_label, self.projected_label):
            lab.setWordWrap(True)

        self.tree = QTreeWidget()
        self.tree.setColumnCount(3)
        self.tree.setHeaderLabels(["batch", "points", "why"])
        self.tree.setRootIsDecorated(True)
        self.tree.setUniformRowHeights(False)
        self.tree.setWordWrap(False)  # the reasons come wrapped (WRAP): every line shown
        self.tree.header().setStretchLastSection(True)
        self.tree.setColumnWidth(0, 64)
        self.tree.setColumnWidth(1, 56)

        line = QFrame()
        line.setFrameShape(QFrame.Shape.HLine)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addLayout(head)
        lay.addWidget(self.status_label)
        lay.addWidget(line)
        lay.addWidget(self.tree, 1)
        self.setMinimumWidth(380)

    # ---------------------------------------------------------------- input
    def reset(self, target: float = math.nan, candidates: int = 0) -> None:
        """A new run (or session): ``target`` (fraction of the width), the candidate points."""
        self.target = float(target)
        self.candidates = int(candidates)
        self.points_decided = 0
        self.batches = 0
        self.uncertainty = math.nan
        self.projected_s = math.nan
        self.stop_reason = ""
        self.planes_done = []
        self.tree.clear()
        self._refresh()

    def add_doc(self, doc: Any) -> None:
        """One :class:`app.documents.DecisionDoc` (GUI thread)."""
        self.add_batch(int(doc.batch), doc.rows, doc.uncertainty, doc.projected_s,
                       doc.stop_reason)  # fmt: skip

    def add_batch(
        self,
        batch: int,
        rows: Sequence[Any],
        uncertainty: float = math.nan,
        projected_s: float = math.nan,
        stop_reason: str = "",
    ) -> None:
        """A batch's decision rows (:class:`app.plans.adaptive.Decision`)."""
        points = [r for r in rows if r.index >= 0]
        others = [r for r in rows if r.index < 0]
        self.points_decided += len(points)
        self.batches = max(self.batches, batch)
        if math.isfinite(uncertainty):
            self.uncertainty = float(uncertainty)
        self.projected_s = float(projected_s)
        if stop_reason:
            self.stop_reason = stop_reason
        groups: dict[str, list[Any]] = {}
        for r in points:
            groups.setdefault(reason_kind(r.reason), []).append(r)
        kinds = ", ".join(f"{len(v)} {k}" for k, v in groups.items())
        ends = ", ".join(r.reason.split(":")[0] for r in others)
        top = QTreeWidgetItem([str(batch), str(len(points)), textwrap.fill(kinds or ends, WRAP)])
        for k, v in groups.items():
            child = QTreeWidgetItem(["", str(len(v)), textwrap.fill(v[0].reason, WRAP)])
            child.setData(2, Qt.ItemDataRole.UserRole, v[0].reason)
            angles = ", ".join(f"({r.phi_i:g}, {r.phi_r:g})" for r in v[:6])
            more = f" … and {len(v) - 6} more" if len(v) > 6 else ""
            child.setToolTip(2, f"{k}: (phi_i, phi_r) = {angles}{more}; plane {v[0].theta:g}")
            top.addChild(child)
        for r in others:
            item = QTreeWidgetItem(["", "", textwrap.fill(r.reason, WRAP)])
            item.setData(2, Qt.ItemDataRole.UserRole, r.reason)
            item.setToolTip(2, r.reason)
            top.addChild(item)
            if r.reason.startswith("plane"):
                self.planes_done.append(r.reason)
        top.setToolTip(2, kinds or ends)
        self.tree.addTopLevelItem(top)
        while self.tree.topLevelItemCount() > MAX_BATCHES:
            self.tree.takeTopLevelItem(0)
        self.tree.collapseAll()
        top.setExpanded(True)
        self.tree.scrollToItem(top)
        self._refresh()

    def show_table(self, table: Any, target: float = math.nan, candidates: int = 0) -> None:
        """A session's decision table (``Session.decisions``), batch by batch."""
        from app.plans.adaptive import decisions_from_table

        self.reset(target, candidates)
        rows = decisions_from_table(table)
        by: dict[int, list[Any]] = {}
        for r in rows:
            by.setdefault(r.batch, []).append(r)
        for b in sorted(by):
            rs = by[b]
            stop = next((r.reason for r in rs if r.reason.startswith("stop")), "")
            u = max((r.uncertainty for r in rs if math.isfinite(r.uncertainty)), default=math.nan)
            self.add_batch(b, rs, u, 0.0 if stop else math.nan, stop)

    # ---------------------------------------------------------------- display
    def _refresh(self) -> None:
        u, t = self.uncertainty, self.target
        if math.isfinite(u):
            text = f"worst vertex uncertainty: <b>{100 * u:.2f}&nbsp;%</b> of the width"
            if math.isfinite(t):
                ok = u <= t
                colour = "#007000" if ok else "#a05000"
                text += (
                    f" — target <b>{100 * t:g}&nbsp;%</b> "
                    f"<span style='color:{colour}'>({'reached' if ok else 'not yet'})</span>"
                )
                self.uncertainty_bar.setValue(int(1000 * min(t / max(u, 1e-12), 1.0)))
        else:
            text = "worst vertex uncertainty: — (no estimate yet)"
            if math.isfinite(t):
                text += f"; target {100 * t:g} % of the width"
            self.uncertainty_bar.setValue(0)
        self.uncertainty_label.setText(text)
        of = f" of {self.candidates} candidates" if self.candidates else ""
        self.points_label.setText(
            f"points decided: <b>{self.points_decided}</b>{of} in {self.batches} batches"
        )
        if self.stop_reason:
            self.projected_label.setText("projected time to stop: stopped")
        elif math.isfinite(self.projected_s):
            self.projected_label.setText(
                f"projected time to stop: <b>{format_duration(self.projected_s)}</b>"
            )
        else:
            self.projected_label.setText("projected time to stop: —")
        lines = list(self.planes_done[-3:])
        if self.stop_reason:
            lines.append(self.stop_reason)
        self.status_label.setText("\n".join(lines))
        self.status_label.setVisible(bool(lines))

    def summary_text(self) -> str:
        """The panel's state as plain text (tests, the log)."""
        text = (
            f"{self.uncertainty_label.text()} | {self.points_label.text()} | "
            f"{self.projected_label.text()} | {self.status_label.text()}"
        )
        return re.sub(r"<[^>]+>", "", text).replace("&nbsp;", " ")
