"""The Views tab's controller: what the views show (a live run's points or a replay up to k),
the estimates made of it, and the redraw.

A live run's documents arrive through :class:`ViewsRouter` (a
:class:`app.documents.DocumentRouter`): they are stored, never drawn at once; :meth:`tick` (the
window's ~15 Hz timer) redraws when something changed and, while a session is browsed, asks
the live estimator (its own process) for an estimate of the data shown, at most every
``estimate_interval_s``. A run's estimates come from the estimator the run subscribes.
"""

from __future__ import annotations

import math
import time
import weakref
from typing import Any

from PySide6.QtCore import QObject, Qt
from PySide6.QtWidgets import QSplitter, QVBoxLayout, QWidget

from app.documents import DecisionDoc, DocumentRouter, EstimateDoc, PointDoc, StartDoc
from app.gui.adaptive_panel import AdaptivePanel
from app.gui.link import LiveBridge
from app.gui.rundata import RunData
from app.gui.views import LiveViews
from app.plans import Limits, Plan, check_plan
from app.run.live_estimate import LiveResult


class ViewsRouter(DocumentRouter):
    """A live run's documents into the data shown (stored only; drawn at the next tick)."""

    def __init__(self, ctl: ViewsController) -> None:
        # a weak reference: no cycle, so the controller is freed by reference counting in the
        # thread that drops it (the GUI's), never by the cyclic collector in another thread
        self.ctl = weakref.proxy(ctl)

    def __call__(self, doc: Any) -> None:
        if self.ctl.mode == "live" and self.ctl.data is not None:
            super().__call__(doc)

    def start(self, doc: StartDoc) -> None:
        if not self.ctl.adaptive:  # an adaptive run's "to do" is its first batches
            self.ctl.data.reachable = doc.to_do
            self.ctl.data.planned = doc.planned

    def point(self, doc: PointDoc) -> None:
        self.ctl.data.add_doc(doc)
        self.ctl.views.mark_points()

    def estimate(self, doc: EstimateDoc) -> None:
        self.ctl.data.add_estimate_doc(doc)
        self.ctl.views.mark_dirty()

    def decision(self, doc: DecisionDoc) -> None:
        self.ctl.adaptive_panel.add_doc(doc)  # a few rows a batch: shown at once


class ViewsController(QObject):
    """See the module docstring. ``live``: the live estimator
    (:class:`app.run.live_estimate.LiveEstimator`) whose results are shown."""

    def __init__(
        self, live: Any, estimate_interval_s: float = 0.5, parent: QObject | None = None
    ) -> None:
        super().__init__(parent)
        self.live = live
        self.estimate_interval_s = estimate_interval_s
        self.views = LiveViews()
        self.adaptive_panel = AdaptivePanel()
        self.adaptive_panel.setVisible(False)
        self.data: RunData | None = None
        self.mode = "none"  # none | live | replay
        self.whole = False  # a replay shows all its points
        self.live_key: object = None  # the key of the running run's estimates (its uid)
        self.adaptive = False  # the live run's plan is adaptive (its total: the candidates)
        self.generation = 0
        self._estimated_at: dict[int, int] = {}
        self._last_estimate_t = 0.0
        self.redraws = 0
        self.redraw_s = 0.0
        self.router = ViewsRouter(self)
        self.bridge = LiveBridge(self)
        self.bridge.result.connect(self.on_estimate)
        live.on_result.append(self.bridge)

        self.page = QWidget()
        self.page_layout = QVBoxLayout(self.page)
        self.page_layout.setContentsMargins(0, 0, 0, 0)
        self.split = QSplitter(Qt.Orientation.Horizontal)
        self.split.addWidget(self.views)
        self.split.addWidget(self.adaptive_panel)
        self.split.setStretchFactor(0, 4)
        self.split.setStretchFactor(1, 1)
        self.split.setChildrenCollapsible(False)
        self.page_layout.addWidget(self.split, 1)

    # ------------------------------------------------------------ what is shown
    def _reset(self, data: RunData | None) -> None:
        self.data = data
        self.generation += 1
        self._estimated_at.clear()
        self.views.clear_results()
        self.views.show_data(data)

    def show_live(self, plan: Plan, key: object, limits: Limits | None = None) -> None:
        """A run begins: empty grids for ``plan``, its estimates (``key``: the run's uid)."""
        self.mode = "live"
        self.live_key = key
        self.adaptive = getattr(plan, "adaptive", None) is not None
        reachable = len(check_plan(plan, limits or Limits()).reachable)
        self._reset(RunData(plan.step_deg, plan.thetas_deg, reachable, len(plan)))
        self.show_adaptive(plan, reachable=reachable)

    def show_replay(self, data: RunData, whole: bool) -> None:
        """A session as it was after some of its points (``whole``: all of them)."""
        self.mode = "replay"
        self.whole = whole
        self._reset(data)

    def show_adaptive(
        self,
        plan: Plan | None,
        table: Any = None,
        reachable: int | None = None,
        limits: Limits | None = None,
    ) -> None:
        """The adaptive panel for ``plan`` (hidden when it is not adaptive); ``table``: a
        session's decisions; ``reachable``: the candidate points (None: the plan's reachable
        ones within ``limits``)."""
        settings = getattr(plan, "adaptive", None) if plan is not None else None
        if settings is None and table is None:
            self.adaptive_panel.setVisible(False)
            return
        target = settings.target if settings is not None else math.nan
        if reachable is None:
            reachable = len(check_plan(plan, limits or Limits()).reachable) if plan else 0
        if table is not None:
            self.adaptive_panel.show_table(table, target, int(reachable))
        else:
            self.adaptive_panel.reset(target, int(reachable))
        self.adaptive_panel.setVisible(True)

    def show_session_decisions(self, session: Any) -> None:
        """A session's adaptive decisions in the adaptive panel (hidden for other plans)."""
        table = getattr(session, "decisions", None)
        if table is None or not len(table):
            self.adaptive_panel.setVisible(False)
            return
        try:
            from app.plans.loader import parse_plan

            plan = parse_plan(session.plan_toml, str(session.path))
        except Exception:  # an unreadable stored plan: the decisions alone
            plan = None
        reach = (getattr(session, "planned", {}) or {}).get("reachable")
        self.show_adaptive(plan, table, int(reach.sum()) if reach is not None else 0)

    # ------------------------------------------------------------ estimates and drawing
    def on_estimate(self, res: LiveResult) -> None:
        """A live estimator result (GUI thread): shown if made for the data shown now."""
        key = self.live_key if self.mode == "live" else self.generation
        if key is not None and res.key == key:
            self.views.set_result(res)

    def request_estimate(self) -> None:
        """Browsing a session: estimate the shown data when it changed."""
        data = self.data
        if data is None or self.mode != "replay" or not self.live.idle:
            return
        now = time.monotonic()
        if now - self._last_estimate_t < self.estimate_interval_s:
            return
        if self._estimated_at.get(self.generation) == len(data):
            return
        self._estimated_at[self.generation] = len(data)
        self._last_estimate_t = now
        self.live.estimate_now(data.vgrid, len(data), key=self.generation, final=self.whole)

    def tick(self) -> bool:
        """Ask for an estimate when due, redraw when something changed; True when it drew."""
        self.request_estimate()
        busy = not self.live.idle
        if busy != self.views.estimating:
            self.views.estimating = busy
            self.views.mark_dirty()
        t0 = time.perf_counter()
        if not self.views.redraw():
            return False
        self.redraws += 1
        self.redraw_s += time.perf_counter() - t0
        return True

    def close(self) -> None:
        if self.bridge in self.live.on_result:
            self.live.on_result.remove(self.bridge)
