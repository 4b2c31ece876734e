"""A simulated run from the UI (the real SimulatedInstrument: emulators on real ports, real
drivers): start, pause, resume, abort; the lamp is off afterwards and the session holds what the
views showed. A device fault during a run is shown to the user and the window keeps working."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt

from app.session import read_session
from tests.gui.conftest import connect_simulated


def test_start_pause_resume_abort(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    assert w.act_start.isEnabled()
    w.plan_panel.select_builtin("paper@2")  # 3403 reachable points: far more than we let run
    qtbot.keyClick(w, Qt.Key.Key_F5)
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 20, timeout=15_000)
    assert w.run.state() in ("running", "paused")

    qtbot.keyClick(w, Qt.Key.Key_Space)  # pause
    qtbot.waitUntil(lambda: w.run.state() == "paused", timeout=5_000)
    done_at = w.run.progress().done
    # the point measured just before the pause reaches the GUI through a queued signal
    qtbot.wait(150)
    paused_at = w.points_seen
    qtbot.wait(300)
    assert w.run.progress().done == done_at  # nothing is measured while paused
    assert w.points_seen == paused_at  # and nothing more reaches the views
    assert w.act_pause.text() == "Resume"

    qtbot.keyClick(w, Qt.Key.Key_Space)  # resume
    qtbot.waitUntil(lambda: w.points_seen >= paused_at + 10, timeout=10_000)

    qtbot.keyClick(w, Qt.Key.Key_Escape)  # abort
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=10_000)
    qtbot.waitUntil(lambda: not w.run.active, timeout=10_000)
    stop = w.last_stop
    assert stop.exit_status == "aborted"
    assert 30 <= stop.points < 3403
    assert w.points_seen == stop.points == len(w.data)
    assert w.link.instrument.lamp.status().on is False  # the lamp is off after an abort
    # Start comes back when the window hears that the engine thread has ended (a queued
    # callback after run.wait), which can be a moment after run.active turns false
    qtbot.waitUntil(w.act_start.isEnabled, timeout=5_000)

    # the session file holds exactly the points the views got, in order
    s = read_session(w.last_session_path)
    assert s.exit_status == "aborted"
    # the simulated instrument was calibrated first (dark + reference, as `acquire` does):
    # the session carries the records and every point its V
    assert {"dark", "reference"} <= set(s.calibration)
    assert w.data.calibrated and np.isfinite(s.points["V"]).all()
    assert len(s.points) == stop.points
    shown = w.data.table()
    np.testing.assert_allclose(s.points["phi_i"], shown["phi_i"])
    np.testing.assert_allclose(s.points["phi_r"], shown["phi_r"])
    # the heat map cells are filled from those points
    g = w.data.planes[90.0]
    assert g.count == stop.points
    assert np.isfinite(g.V).sum() == stop.points
    # the views drew them (the image holds the grid)
    w.views.redraw(force=True)
    img = w.views.heat.image.image
    assert img is not None and int(np.isfinite(img).sum()) == stop.points
    assert str(w.last_session_path) in w.recent_files()
    assert not [m for m in messages if m[0] == "error"], messages.texts()


def test_device_fault_during_run_is_shown(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.points_seen >= 10, timeout=15_000)
    w.link.instrument.devices.lamp.open_interlock()  # someone opens the enclosure
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=10_000)
    qtbot.waitUntil(lambda: not w.run.active, timeout=10_000)
    assert w.last_stop.exit_status == "failed"
    assert "interlock" in w.last_stop.reason
    errors = [m for m in messages if m[0] == "error"]
    assert errors and "interlock" in errors[-1][2] and "lamp off" in errors[-1][2]
    assert "interlock" in w.instrument_panel.lamp_label.text().lower()
    assert w.link.instrument.devices.lamp.is_on is False
    # the window still works: the stored points are readable, a new dry run is possible
    assert len(read_session(w.last_session_path).points) == w.last_stop.points
    w.link.instrument.devices.lamp.close_interlock()
    w.plan_panel.select_builtin("paper@10")
    w.request_dry_run()
    qtbot.waitUntil(lambda: w.plan_panel.last_dry_run is not None, timeout=10_000)
    assert w.plan_panel.last_dry_run.points == len(w.plan_panel.plan())


def test_servo_error_shown_while_idle(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    panel = w.instrument_panel
    qtbot.waitUntil(lambda: panel.axis_labels["light"].text() != "—", timeout=5_000)
    assert panel.axis_labels["light"].text().endswith("deg")
    assert panel.servo_errors.text() == "none"
    w.link.instrument.devices.bus.servo("detector").inject_hardware_error(0x04)  # overheating
    qtbot.waitUntil(lambda: "overheating" in panel.servo_errors.text(), timeout=10_000)
    assert "detector" in panel.servo_errors.text()
    assert "#c00000" in panel.servo_errors.styleSheet()
    assert w.link is not None  # still connected, no crash


def test_live_estimates_reach_views_and_session(qtbot, window, messages):
    """The estimator (its own process) estimates as points come; its results are drawn and
    put into the stream as estimate documents, which the session stores."""
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@5")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 150, timeout=15_000)
    w.pause_run()
    qtbot.waitUntil(lambda: w.run.state() == "paused", timeout=5_000)
    qtbot.waitUntil(lambda: len(w.data.estimates) >= 1, timeout=20_000)
    res = w.views.results[90.0]
    assert res.estimate is not None and len(res.estimate.faces) >= 1
    assert res.point_count <= w.points_seen
    doc_est = w.data.estimates[-1]
    assert doc_est.point_count >= w.run.publish_every
    assert doc_est.x[0] == 0.0 and doc_est.z[0] == 0.0  # normalised profile
    w.abort_run()
    qtbot.waitUntil(lambda: w.last_stop is not None and not w.run.active, timeout=10_000)
    s = read_session(w.last_session_path)
    assert [e.point_count for e in s.estimates] == [e.point_count for e in w.data.estimates]
    # the estimate drawn before the abort is stored as it was drawn (the final estimate after
    # the pause may have more points than it, so it is found by its point count)
    stored = [e for e in s.estimates if e.point_count == doc_est.point_count]
    assert stored
    np.testing.assert_allclose(stored[-1].x, doc_est.x)
    # the final estimate of the points measured (made before the stop document) is stored last
    assert s.estimates[-1].point_count == len(s.points)
    # drawn: the profile view holds the newest estimate, the residual map has values
    qtbot.waitUntil(lambda: w.views.results[90.0].point_count == len(s.points), timeout=10_000)
    res = w.views.results[90.0]
    w.views.redraw(force=True)
    x, _ = w.views.i_prof.getData()
    np.testing.assert_allclose(x, res.estimate.profile.x)
    assert np.isfinite(w.views.resid.image.image).any()
