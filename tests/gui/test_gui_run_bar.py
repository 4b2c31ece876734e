"""The run bar says what is true (issue 24): connected is not "connecting…"; during a
Calibration-tab step Abort is on and Start off (and does nothing); after the step Start is back;
a replay after a run shows the replay, not the run's "done"."""

from __future__ import annotations

from PySide6.QtCore import Qt

from tests.gui.conftest import connect_simulated


def test_the_run_bar_during_a_calibration_step(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    qtbot.waitUntil(lambda: "idle: connected to simulated" in w.state_label.text(), timeout=2_000)
    assert w.act_start.isEnabled()
    w.calibration_panel.buttons["dark"].click()
    assert w.phase() == "calibrating"
    assert w.act_abort.isEnabled() and w.act_pause.isEnabled()
    assert not w.act_start.isEnabled()
    assert not w.calibration_panel.buttons["reference"].isEnabled()
    qtbot.keyClick(w, Qt.Key.Key_F5)  # Start: disabled, and the window refuses it too
    w.start_run()
    assert w.run is None and w.run_ctl.preparing is None
    w.update_status()
    assert w.state_label.text().strip() == "calibrating: calibration dark"
    qtbot.waitUntil(lambda: "done" in w.calibration_panel.results["dark"].text(), timeout=10_000)
    qtbot.waitUntil(w.act_start.isEnabled, timeout=2_000)
    assert w.phase() == "idle" and w.run is None
    assert not messages, messages.texts()


def test_a_replay_after_a_run_shows_the_replay(qtbot, window, tmp_path):
    """After an aborted run the bar says aborted; its session replayed says "replay", with the
    same total as the live run (the reachable points: paper@5 plans 595, reaches 561)."""
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@5")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 30, timeout=20_000)
    live_total = w.data.reachable
    assert w.data.planned == 595
    w.abort_run()
    qtbot.waitUntil(lambda: w.last_stop is not None and w.run_closed, timeout=30_000)
    w.update_status()
    assert w.state_label.text().strip().startswith("aborted: ")
    n_run = w.last_stop.points
    w.open_session(w.last_session_path)
    qtbot.waitUntil(lambda: w.mode == "replay" and w.source is not None, timeout=10_000)
    n = len(w.source)
    assert n == n_run
    qtbot.wait(200)  # a few ticks of the run bar
    assert w.state_label.text().strip() == f"replay: {n} of {n} stored points"
    assert "done" not in w.state_label.text() and "aborted" not in w.state_label.text()
    # the progress bar is the replay's too, not the last run's
    assert w.progress.format() == "%v / %m stored points"
    assert (w.progress.value(), w.progress.maximum()) == (n, n)
    assert live_total == w.source.reachable == 561  # one total, live and replay
    assert w.source.planned == 595  # and the plan's own count, named as such
    w.views.redraw(force=True)
    assert "of 561 reachable (595 planned)" in w.views.summary.text()
