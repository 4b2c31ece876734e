"""The Plan panel: choose ``paper``, a grid or a TOML plan; dry run and the path picture.

:meth:`PlanPanel.plan` builds the :class:`app.plans.Plan` from the widgets (an
:class:`estimation.errors.InputError` naming the field when one is wrong). The dry run itself
(:func:`app.plans.dry_run`, which orders the points) runs in a worker; :meth:`show_dry_run`
draws its result: reachable points, unreachable ones (red crosses) and the route over
(phi_i, phi_r), one colour a plane.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPlainTextEdit,
    QPushButton,
    QSpinBox,
    QStackedWidget,
    QVBoxLayout,
    QWidget,
)

from app.plans import GridSweep, HalfVectorSweep, Plan, format_duration, load_plan
from app.plans.dryrun import DryRun
from app.plans.model import AdaptiveSettings, PlanPoint, adaptive_plan
from estimation.errors import InputError

from .views import colour

KINDS = ("paper (built-in)", "grid", "TOML file")


def parse_list(text: str, what: str) -> tuple[float, ...]:
    """``"60, 90"`` → (60.0, 90.0); InputError naming ``what`` otherwise."""
    parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{what}: {text!r} is not a list of numbers (degrees)") from None
    if not values:
        raise InputError(f"{what}: give at least one value (degrees)")
    return values


def _range(start: float, stop: float, step: float, what: str) -> tuple[float, ...]:
    if step <= 0:
        raise InputError(f"{what}: step must be positive, not {step:g}")
    if stop < start:
        raise InputError(f"{what}: stop {stop:g} is below start {start:g}")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    return tuple(float(round(start + k * step, 9)) for k in range(n))


class PlanPanel(QWidget):
    """Plan choice and dry run; emits :attr:`dry_run_requested` when asked or changed."""

    dry_run_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.kind = QComboBox()
        self.kind.addItems(KINDS)
        self.stack = QStackedWidget()
        self.kind.currentIndexChanged.connect(self.stack.setCurrentIndex)

        # paper
        paper = QWidget()
        f = QFormLayout(paper)
        self.paper_step = QDoubleSpinBox(decimals=2, minimum=0.25, maximum=45.0, value=5.0)
        self.paper_step.setSuffix(" deg")
        self.paper_thetas = QLineEdit("90")
        self.paper_sides = QComboBox()
        self.paper_sides.addItems(["lower", "upper", "both"])
        self.h_min = QDoubleSpinBox(decimals=2, minimum=0.0, maximum=180.0, value=0.0)
        self.h_max = QDoubleSpinBox(decimals=2, minimum=0.0, maximum=180.0, value=180.0)
        f.addRow("grid step s:", self.paper_step)
        f.addRow("planes theta (deg):", self.paper_thetas)
        f.addRow("side:", self.paper_sides)
        f.addRow("half vector from (deg):", self.h_min)
        f.addRow("half vector to (deg):", self.h_max)
        self.adaptive = QCheckBox("adaptive: measure only what the estimate needs")
        self.adaptive_target = QDoubleSpinBox(decimals=2, minimum=0.01, maximum=50.0, value=0.5)
        self.adaptive_target.setSuffix(" % of the width")
        self.adaptive_points = QSpinBox(minimum=0, maximum=1_000_000, value=0)
        self.adaptive_points.setSpecialValueText("no point budget")
        f.addRow(self.adaptive)
        f.addRow("adaptive target:", self.adaptive_target)
        f.addRow("adaptive point budget:", self.adaptive_points)
        # grid
        grid = QWidget()
        f = QFormLayout(grid)
        self.grid_thetas = QLineEdit("90")
        self.grid_pi = [QDoubleSpinBox(decimals=2, minimum=0.0, maximum=180.0) for _ in range(3)]
        self.grid_pr = [QDoubleSpinBox(decimals=2, minimum=0.0, maximum=180.0) for _ in range(3)]
        for w, v in zip(self.grid_pi + self.grid_pr, (10, 80, 10, 100, 170, 10), strict=True):
            w.setValue(v)
        f.addRow("planes theta (deg):", self.grid_thetas)
        for name, ws in (("phi_i", self.grid_pi), ("phi_r", self.grid_pr)):
            row = QHBoxLayout()
            for lab, w in zip(("from", "to", "step"), ws, strict=True):
                row.addWidget(QLabel(lab))
                row.addWidget(w)
            f.addRow(f"{name} (deg):", row)
        # TOML file
        tf = QWidget()
        h = QHBoxLayout(tf)
        self.toml_path = QLineEdit()
        self.toml_path.setPlaceholderText("plan TOML, e.g. config/plans/quick-check.toml")
        b = QPushButton("Browse…")
        b.clicked.connect(self._browse)
        h.addWidget(self.toml_path)
        h.addWidget(b)
        for w in (paper, grid, tf):
            self.stack.addWidget(w)

        choose = QGroupBox("Plan")
        v = QVBoxLayout(choose)
        v.addWidget(self.kind)
        v.addWidget(self.stack)
        self.dry_btn = QPushButton("Dry run")
        self.dry_btn.clicked.connect(self.dry_run_requested)
        v.addWidget(self.dry_btn)
        self.summary = QLabel("no dry run yet")
        self.summary.setWordWrap(True)
        v.addWidget(self.summary)
        self.unreachable = QPlainTextEdit(readOnly=True)
        self.unreachable.setPlaceholderText("unreachable points (none)")
        self.unreachable.setMaximumHeight(160)
        v.addWidget(QLabel("Unreachable points:"))
        v.addWidget(self.unreachable)
        v.addStretch(1)

        self.path = pg.PlotWidget()
        self.path.setTitle("path over (phi_i, phi_r)", size="10pt")
        self.path.setLabel("bottom", "phi_i (deg)")
        self.path.setLabel("left", "phi_r (deg)")
        self.path.setAspectLocked(True)
        self.path.showGrid(x=True, y=True, alpha=0.25)
        self.path.addLegend(offset=(5, 5))
        self.path.setRange(xRange=(0, 180), yRange=(0, 180))

        lay = QHBoxLayout(self)
        choose.setMaximumWidth(460)
        lay.addWidget(choose)
        lay.addWidget(self.path, 1)
        self.last_dry_run: DryRun | None = None

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Plan", "", "TOML (*.toml)")
        if path:
            self.toml_path.setText(path)
            self.kind.setCurrentIndex(2)

    # ------------------------------------------------------------ plan
    def plan(self) -> Plan:
        """The plan the widgets describe (InputError naming the field when one is wrong)."""
        k = self.kind.currentIndex()
        if k == 0:
            thetas = parse_list(self.paper_thetas.text(), "planes theta")
            s = self.paper_step.value()
            sweep = HalfVectorSweep(
                thetas, s, self.paper_sides.currentText(), self.h_min.value(), self.h_max.value()
            )
            if self.h_min.value() > self.h_max.value():
                raise InputError("half vector range: 'from' is above 'to'")
            desc = f"paper sweeps, step {s:g} deg, theta {', '.join(f'{t:g}' for t in thetas)}"
            plan = Plan(f"paper@{s:g}", (sweep,), desc, source="gui")
            if self.adaptive.isChecked():  # the candidate grid: every half vector, lower side
                budget = self.adaptive_points.value() or None
                settings = AdaptiveSettings(self.adaptive_target.value() / 100.0, budget)
                plan = adaptive_plan(s, thetas, settings)
        elif k == 1:
            thetas = parse_list(self.grid_thetas.text(), "planes theta")
            pi = _range(*(w.value() for w in self.grid_pi), "phi_i range")
            pr = _range(*(w.value() for w in self.grid_pr), "phi_r range")
            plan = Plan("grid", (GridSweep(thetas, pi, pr),), "grid from the GUI", source="gui")
        else:
            path = self.toml_path.text().strip()
            if not path:
                raise InputError("plan file: choose a TOML plan file")
            plan = load_plan(path)
        for t in plan.thetas_deg:
            if not 0 < t < 180:
                raise InputError(f"planes theta: {t:g} deg is outside (0, 180)")
        if len(plan) == 0:
            raise InputError(f"plan {plan.name}: no points")
        return plan

    def select_builtin(self, spec: str) -> None:
        """Set the widgets from ``paper`` / ``paper@S`` or a TOML path."""
        if spec.startswith(("paper", "adaptive")):
            self.kind.setCurrentIndex(0)
            self.adaptive.setChecked(spec.startswith("adaptive"))
            step = float(spec.split("@", 1)[1]) if "@" in spec else 1.0
            self.paper_step.setValue(step)
        else:
            self.kind.setCurrentIndex(2)
            self.toml_path.setText(spec)

    # ------------------------------------------------------------ dry run
    def show_dry_run(self, plan: Plan, dr: DryRun, route: list[PlanPoint]) -> None:
        self.last_dry_run = dr
        self.summary.setText(
            f"<b>{plan.name}</b>: {dr.points} points, {dr.reachable} reachable, "
            f"{len(dr.unreachable)} unreachable; ETA <b>{format_duration(dr.eta_s)}</b> "
            f"(moves {format_duration(dr.move_s)}); motion "
            + ", ".join(f"{k} {v:.0f} deg" for k, v in dr.motion_deg.items())
            + (f"; {dr.side_changes} side changes" if dr.side_changes else "")
        )
        lines = [
            f"#{p.index} (theta {p.theta_deg:g}, phi_i {p.phi_i_deg:g}, phi_r {p.phi_r_deg:g}): {r}"
            for p, r in dr.unreachable[:200]
        ]
        if len(dr.unreachable) > 200:
            lines.append(f"… and {len(dr.unreachable) - 200} more")
        self.unreachable.setPlainText("\n".join(lines))
        self.path.clear()
        thetas = sorted({p.theta_deg for p in route} | {p.theta_deg for p, _ in dr.unreachable})
        for k, t in enumerate(thetas):
            pts = [p for p in route if p.theta_deg == t]
            if not pts:
                continue
            x = np.array([p.phi_i_deg for p in pts])
            y = np.array([p.phi_r_deg for p in pts])
            c = colour(k)
            self.path.plot(
                x,
                y,
                pen=pg.mkPen(c + (150,), width=1),
                symbol="o",
                symbolSize=3,
                symbolBrush=c,
                symbolPen=None,
                name=f"route theta {t:g} ({len(pts)} pts)",
            )
            self.path.plot(
                [x[0]], [y[0]], pen=None, symbol="s", symbolSize=9, symbolBrush=(0, 0, 0)
            )
        if dr.unreachable:
            ux = np.array([p.phi_i_deg for p, _ in dr.unreachable])
            uy = np.array([p.phi_r_deg for p, _ in dr.unreachable])
            self.path.plot(
                ux,
                uy,
                pen=None,
                symbol="x",
                symbolSize=7,
                symbolPen=pg.mkPen((214, 39, 40), width=1.5),
                name=f"unreachable ({len(ux)})",
            )
        self.path.setRange(xRange=(0, 180), yRange=(0, 180))

    def show_error(self, text: str) -> None:
        self.summary.setText(f'<span style="color:#c00000">{text}</span>')

    def show_warning(self, text: str) -> None:
        self.summary.setText(f'<span style="color:#a06000">{text}</span>')
