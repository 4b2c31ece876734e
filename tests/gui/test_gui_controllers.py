"""Each controller of the window on its own (issue 24, "a GUI of small parts"): constructed
without the MainWindow, on the real simulated instrument (emulators behind the real drivers)
and the real run service, session files and estimator."""

from __future__ import annotations

import gc
import threading
import time

import pytest

from app.documents import PointDoc, StartDoc, StopDoc
from app.gui.calibration_controller import CalibrationController
from app.gui.instrument_controller import InstrumentController
from app.gui.link import InstrumentLink
from app.gui.main_window import default_instrument_factory
from app.gui.plan_controller import PlanController, simulated_limits_motion
from app.gui.replay_controller import ReplayController
from app.gui.run_bar import RunBar, RunBarController
from app.gui.run_controller import RunController
from app.gui.tasks import BackgroundTasks
from app.gui.views_controller import ViewsController
from app.plans import Limits, resolve_plan
from app.run.live_estimate import LiveEstimator
from estimation.estimator import EstimateOptions
from tests.gui.sessions import record_session


@pytest.fixture(autouse=True)
def _garbage_collected_here():
    """These controllers have no window, so no GuiThreadCollector (app/gui/gui_gc.py): the
    automatic collector is off while a test runs and the garbage is collected in this, the GUI
    thread, at its end. Otherwise a later engine or estimator thread could free Qt objects made
    here (the deadlock docs/gui.md describes), and a later test hang."""
    gc.disable()
    try:
        yield
    finally:
        gc.collect()
        gc.enable()


@pytest.fixture
def tasks(qtbot):
    before = set(threading.enumerate())
    t = BackgroundTasks()
    yield t
    t.close()
    left = [x for x in threading.enumerate() if x not in before and x.is_alive()]
    for x in left:
        x.join(5.0)


@pytest.fixture
def link(monkeypatch, tmp_path):
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    lk = InstrumentLink(default_instrument_factory(True, ""), simulated=True)
    yield lk
    lk.close()


@pytest.fixture
def live():
    est = LiveEstimator(None, options=EstimateOptions(time_budget_s=3.0, uncertainty=False))
    yield est
    est.close()


def _status_starts(docs: list) -> int:
    return sum(1 for d in docs if isinstance(d, StartDoc) and d.plan_name == "command status")


# ------------------------------------------------------------------------------ instrument
def test_instrument_controller_polls_one_command_at_a_low_rate(qtbot, tasks, monkeypatch, tmp_path):
    """Connected and idle, the status is one engine command now and then (not an engine and
    thread a second); while the devices are held none is sent; a run's point documents update
    the panel without any device call."""
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    ctl = InstrumentController(tasks, default_instrument_factory)
    qtbot.addWidget(ctl.panel)
    ctl.connect_instrument(True, "")
    assert ctl.phase() == "connecting" and ctl.status_text() == "connecting…"
    qtbot.waitUntil(lambda: ctl.link is not None, timeout=15_000)
    try:
        assert ctl.idle_text() == "idle: connected to simulated"
        panel = ctl.panel
        qtbot.waitUntil(lambda: panel.axis_labels["light"].text().endswith("deg"), timeout=5_000)
        docs: list = []
        ctl.link.commands.subscribers.append(docs.append)
        qtbot.wait(2500)  # the tab hidden: no status command in 2.5 s
        assert _status_starts(docs) == 0
        ctl.set_shown(True)  # shown: one at once, then one every POLL_SHOWN_MS
        qtbot.waitUntil(lambda: _status_starts(docs) == 1, timeout=3_000)
        qtbot.wait(2000)
        assert _status_starts(docs) <= 2
        assert any(isinstance(d, StopDoc) and d.exit_status == "success" for d in docs)

        ctl.devices_busy = lambda: True  # a run holds the devices: its documents say it
        n = ctl.polls
        ctl.poll()
        assert ctl.polls == n
        doc = PointDoc("u", 1, time.time(), 7, 90.0, {"light": 30.0, "detector": 150.0},
                       {"light": 30.01, "detector": 149.98, "tilt": 90.0}, 2e-6, 1e-9, 1,
                       1e-9, 0.998)  # fmt: skip
        ctl.status(doc)
        assert panel.axis_labels["light"].text() == "30.01 deg"
        assert panel.axis_labels["detector"].text() == "149.98 deg"
        assert "output 0.998" in panel.lamp_label.text()
        assert "(from the run's documents)" in panel.updated.text()
        ctl.status(StopDoc("u", 2, time.time(), "failed", "lamp: interlock open", 1))
        assert "interlock" in panel.lamp_label.text() and "#c00000" in panel.lamp_label.styleSheet()
    finally:
        ctl.close()


# ------------------------------------------------------------------------------ plan
def test_plan_controller_checks_the_plan_at_start(qtbot, tasks):
    ctl = PlanController(tasks)
    qtbot.addWidget(ctl.panel)
    said: list = []
    ctl.message.connect(lambda *m: said.append(m))
    limits, _motion = simulated_limits_motion()
    ctl.panel.select_builtin("paper@5")
    plan = ctl.plan_to_start(limits)
    assert plan is not None and len(plan) == 595
    assert "34 of 595 points are unreachable" in ctl.panel.summary.text()
    assert not said  # no pop-up for a plan partly outside the limits
    nowhere = Limits(axes={"light": (170.0, 175.0), "detector": (5.0, 10.0)})
    assert ctl.plan_to_start(nowhere) is None
    assert said[-1][:2] == ("error", "Plan outside the limits")
    ctl.request_dry_run()
    qtbot.waitUntil(lambda: ctl.panel.last_dry_run is not None, timeout=10_000)
    assert ctl.panel.last_dry_run.reachable == 561


# ------------------------------------------------------------------------------ calibration
def test_calibration_controller_runs_a_step_and_lists_the_record(qtbot, tasks, link):
    ctl = CalibrationController(tasks)
    qtbot.addWidget(ctl.panel)
    changes: list = []
    ctl.changed.connect(lambda: changes.append(ctl.phase()))
    assert not ctl.calibrate("dark")  # no instrument yet
    ctl.set_link(link)
    assert ctl.calibrate("dark")
    assert ctl.phase() == "calibrating"
    assert ctl.status_text() == "calibrating: calibration dark"
    assert not ctl.calibrate("reference")  # one step at a time
    qtbot.waitUntil(lambda: "done" in ctl.panel.results["dark"].text(), timeout=15_000)
    assert ctl.phase() is None and changes == ["calibrating", None]
    qtbot.waitUntil(lambda: ctl.panel.table.rowCount() == 1, timeout=5_000)
    assert ctl.panel.table.item(0, 0).text() == "dark"


# ------------------------------------------------------------------------------ run
def test_run_controller_runs_pauses_and_aborts(qtbot, tasks, link, live, tmp_path):
    """A run prepared and launched by the controller alone: its documents counted and handed
    on, the elapsed time standing still while paused, "aborted" said as aborted."""
    ctl = RunController(tasks, live, tmp_path / "sessions")
    got: list = []
    ctl.document.connect(got.append)
    assert ctl.start(link, resolve_plan("paper@5"))
    assert ctl.phase() == "preparing"
    assert ctl.status_text() == "preparing the run (calibration, session file)…"
    qtbot.waitUntil(lambda: ctl.active and ctl.points_seen >= 20, timeout=30_000)
    ctl.pause()
    qtbot.waitUntil(lambda: ctl.run.state() == "paused", timeout=5_000)
    e1 = ctl.run.progress().elapsed_s
    qtbot.wait(500)
    assert ctl.run.progress().elapsed_s == pytest.approx(e1, abs=0.05)
    assert ctl.status_text().startswith(f"paused: {ctl.run.progress().done}/561, elapsed ")
    assert ctl.abort()
    qtbot.waitUntil(lambda: ctl.last_stop is not None and ctl.run_closed, timeout=15_000)
    stop = ctl.last_stop
    assert stop.exit_status == "aborted" and stop.points == ctl.points_seen
    assert ctl.status_text() == ""  # nothing goes on
    assert ctl.status_text(active_only=False).startswith(f"aborted: {stop.points}/561")
    assert "done" not in ctl.status_text(active_only=False)
    kinds = [d.kind for d in got]
    assert kinds.count("start") == 1 and kinds[-1] == "stop"
    assert kinds.count("point") == stop.points
    assert ctl.last_session_path.exists()


# ------------------------------------------------------------------------------ views
def test_views_controller_routes_documents_with_units(qtbot, live):
    ctl = ViewsController(live)
    qtbot.addWidget(ctl.page)
    plan = resolve_plan("paper@10")
    ctl.show_live(plan, key="uid-1")
    ctl.router(StartDoc("uid-1", 0, 0.0, plan.name, "", planned=136, to_do=120))
    for k, (pi, pr) in enumerate(((20.0, 150.0), (30.0, 140.0), (40.0, 130.0))):
        ctl.router(PointDoc("uid-1", k + 1, 0.0, k, 90.0, {"light": pi, "detector": pr},
                            {"light": pi, "detector": pr}, 1e-6, 0.0, 1, 0.0, 1.0,
                            visible=0.1 * (k + 1)))  # fmt: skip
    assert len(ctl.data) == 3 and ctl.data.reachable == 120 and ctl.data.planned == 136
    assert ctl.tick()  # something changed: drawn
    v = ctl.views
    assert "3 of 120 reachable (136 planned) points" in v.summary.text()
    img = v.heat.image.image  # indexed [x, y] = [phi_i, phi_r], as app/plots.py
    assert img[1, 14] == pytest.approx(0.1)
    for plot in (v.heat, v.slice, v.dh, v.dm, v.inter, v.profile, v.resid):
        for side in ("left", "bottom"):
            label = plot.getAxis(side).labelText
            assert "(" in label and label.endswith(")"), (plot, side, label)  # a unit
    assert v.heat.bar.axis.labelText == "V (per unit width)"
    assert v.resid.bar.axis.labelText.endswith("(per unit width)")
    v.quantity.setCurrentIndex(1)
    ctl.tick()
    assert v.heat.bar.axis.labelText == "net current (A)"
    ctl.close()


# ------------------------------------------------------------------------------ replay
def test_replay_controller_timeline_and_recent(qtbot, tasks, tmp_path, settings):
    path = record_session(tmp_path / "r.h5", "paper@10")
    ctl = ReplayController(tasks, settings)
    qtbot.addWidget(ctl.bar)
    shown: list = []
    ctl.shown.connect(lambda data, whole: shown.append((len(data), whole)))
    ctl.open_session(path)
    qtbot.waitUntil(lambda: ctl.source is not None, timeout=10_000)
    n = len(ctl.source)
    assert shown[-1] == (n, True) and n == ctl.source.reachable == 136
    assert ctl.status_text() == f"replay: {n} of {n} stored points"
    ctl.timeline.setValue(40)
    assert shown[-1] == (40, False)
    assert ctl.status_text() == f"replay: 40 of {n} stored points"
    assert f"point 40 of {n}" in ctl.timeline_label.text()
    assert ctl.recent_files() == [str(path.resolve())]
    assert "status: success" in ctl.session_text.toPlainText()
    ctl.leave()
    assert not ctl.active and ctl.status_text() == ""
    ctl.close()


# ------------------------------------------------------------------------------ run bar
def test_run_bar_controller_says_what_goes_on(qtbot, tasks, settings, live, tmp_path, link):
    from PySide6.QtWidgets import QMainWindow

    win = QMainWindow()
    qtbot.addWidget(win)
    ins = InstrumentController(tasks, lambda sim, cfg: link)
    cal = CalibrationController(tasks)
    run = RunController(tasks, live, tmp_path)
    rep = ReplayController(tasks, settings)
    bar = RunBar(win)
    ctl = RunBarController(bar, ins, cal, run, rep)
    ctl.update_status()
    assert ctl.phase() == "idle" and bar.state_label.text().strip() == "idle: not connected"
    assert not bar.act_start.isEnabled() and not bar.estop_btn.isEnabled()
    ins.link = link
    cal.set_link(link)
    ctl.refresh()
    assert bar.act_start.isEnabled() and bar.estop_btn.isEnabled() and bar.act_abort.isEnabled()
    assert bar.state_label.text().strip() == "idle: connected to simulated"
    cal.calibrate("dark")
    assert ctl.phase() == "calibrating" and not bar.act_start.isEnabled()
    assert bar.state_label.text().strip() == "calibrating: calibration dark"
    ctl.abort()  # Abort acts on the step: it ends, nothing stored, the bar says aborted
    qtbot.waitUntil(lambda: ctl.phase() == "idle", timeout=5_000)
    assert bar.state_label.text().strip().startswith("aborted: calibration dark: ")
    assert "failed" in cal.panel.results["dark"].text()
    ins.link = None  # the link is closed by its fixture
    ins.close()
    for c in (cal.panel, rep.bar):
        qtbot.addWidget(c)
    rep.close()
