"""The Plan tab's controller: the plan chosen, its dry run (in a worker) and the check at Start.

At Start a plan with no reachable point is refused with a message; one with unreachable points
gets one line in the Plan tab and the log, with the engine's count (no pop-up).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from importlib import resources
from typing import Any

from PySide6.QtCore import QObject, Signal

from app.gui.plan_panel import PlanPanel
from app.gui.tasks import BackgroundTasks
from app.plans import Limits, MotionParams, Plan, check_plan, dry_run
from estimation.errors import InputError

log = logging.getLogger("app.gui")

LimitsMotion = Callable[[], tuple[Limits, MotionParams]]


def simulated_limits_motion() -> tuple[Limits, MotionParams]:
    """The limits and motion model of the bundled simulated instrument (no instrument yet)."""
    try:
        from app.config import load_config

        with resources.as_file(resources.files("config") / "simulated.toml") as path:
            cfg = load_config(path)
        return cfg.limits(), cfg.motion()
    except Exception:
        return Limits(), MotionParams()


class PlanController(QObject):
    """See the module docstring; ``limits_motion``: the connected instrument's limits and
    motion model (default: the simulated instrument's)."""

    message = Signal(str, str, str)  # level, title, text

    def __init__(
        self,
        tasks: BackgroundTasks,
        panel: PlanPanel | None = None,
        limits_motion: LimitsMotion | None = None,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.panel = panel if panel is not None else PlanPanel()
        self.limits_motion = limits_motion or simulated_limits_motion
        self.panel.dry_run_requested.connect(self.request_dry_run)

    def current_plan(self) -> Plan | None:
        """The panel's plan, or None after a message saying what is wrong."""
        try:
            return self.panel.plan()
        except InputError as exc:
            self.panel.show_error(str(exc))
            self.message.emit("error", "Plan error", str(exc))
            return None

    def quiet_plan(self) -> Plan | None:
        """The panel's plan, None (no message) when it is not valid."""
        try:
            return self.panel.plan()
        except InputError:
            return None

    def request_dry_run(self) -> None:
        plan = self.current_plan()
        if plan is None:
            return
        limits, motion = self.limits_motion()
        self.panel.summary.setText("dry run…")

        def work() -> tuple[Any, list]:
            from app.plans.ordering import order_points

            check = check_plan(plan, limits)
            route = list(order_points(list(check.reachable), motion, limits).points)
            return dry_run(plan, limits, motion, order=[p.index for p in route]), route

        def done(result: tuple[Any, list]) -> None:
            self.panel.show_dry_run(plan, *result)

        self.tasks.submit(work, done, lambda e: self.panel.show_error(str(e)))

    def plan_to_start(self, limits: Limits) -> Plan | None:
        """The plan checked against ``limits``: None (after a message) when it is not valid or
        reaches no point; unreachable points are said once, here and in the log."""
        plan = self.current_plan()
        if plan is None:
            return None
        check = check_plan(plan, limits)
        if not check.reachable:
            first = "; ".join(f"#{p.index}: {r}" for p, r in check.unreachable[:3])
            self.message.emit(
                "error",
                "Plan outside the limits",
                f"plan {plan.name}: no point is reachable ({first})",
            )
            return None
        if check.unreachable:
            first = "; ".join(
                f"#{p.index} (theta {p.theta_deg:g}, phi_i {p.phi_i_deg:g}, "
                f"phi_r {p.phi_r_deg:g}): {r}"
                for p, r in check.unreachable[:3]
            )
            n = len(check.unreachable)
            text = (
                f"plan {plan.name}: {n} of {check.total} points are unreachable and will not "
                f"be measured: {first}" + (f"; and {n - 3} more" if n > 3 else "")
            )
            log.warning("%s", text)
            self.panel.show_warning(text)
        return plan

    # ------------------------------------------------------------ settings
    def restore(self, settings: Any) -> None:
        p = self.panel
        step = settings.value("plan/step")
        if step is not None:
            try:
                p.paper_step.setValue(float(step))
            except (TypeError, ValueError):
                pass
        p.paper_thetas.setText(str(settings.value("plan/thetas", "90")))
        p.toml_path.setText(str(settings.value("plan/toml", "")))
        try:
            p.kind.setCurrentIndex(int(settings.value("plan/kind", 0)))
        except (TypeError, ValueError):
            pass

    def save(self, settings: Any) -> None:
        p = self.panel
        settings.setValue("plan/step", p.paper_step.value())
        settings.setValue("plan/thetas", p.paper_thetas.text())
        settings.setValue("plan/toml", p.toml_path.text())
        settings.setValue("plan/kind", p.kind.currentIndex())
