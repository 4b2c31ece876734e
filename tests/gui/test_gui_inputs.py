"""Bad input in the GUI: a config with an error, a bad plan file, a plan outside the limits —
each a message that says what and where, and the window keeps running. Also the Log panel,
the settings kept between runs, the calibration tab without its package, the dry-run picture."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from PySide6.QtCore import QSettings

from app.gui.main_window import MainWindow
from tests.gui.conftest import connect_simulated

CONFIG = Path(__file__).resolve().parents[2] / "config" / "simulated.toml"


def test_bad_config_dialog(qtbot, window, messages, tmp_path):
    w = window
    bad = tmp_path / "lab.toml"
    text = CONFIG.read_text().replace("servo_id = 2\n", "servo_id = 300\n", 1)
    bad.write_text(text)
    w.connect_instrument(False, str(bad))
    qtbot.waitUntil(lambda: len(messages) >= 1, timeout=10_000)
    level, title, msg = messages[-1]
    assert (level, title) == ("error", "Config error")
    assert str(bad) in msg and "servo_id" in msg and "300" in msg
    assert "[goniometer.axes.detector]" in msg
    assert w.link is None and w.instrument_panel.connect_btn.isEnabled()

    missing = tmp_path / "nope.toml"
    w.connect_instrument(False, str(missing))
    qtbot.waitUntil(lambda: len(messages) >= 2, timeout=10_000)
    assert str(missing) in messages[-1][2] and "not found" in messages[-1][2]

    syntax = tmp_path / "syntax.toml"
    syntax.write_text("[goniometer\nport = 1\n")
    w.connect_instrument(False, str(syntax))
    qtbot.waitUntil(lambda: len(messages) >= 3, timeout=10_000)
    assert str(syntax) in messages[-1][2] and "TOML" in messages[-1][2]


def test_bad_plan_file_and_dry_run(qtbot, window, messages, tmp_path):
    w = window
    plan = tmp_path / "plan.toml"
    plan.write_text('name = "x"\n[[sweep]]\nkind = "half-vector"\ntheta_deg = [90]\n'
                    "step_deg = 500\n")  # fmt: skip
    w.plan_panel.select_builtin(str(plan))
    w.request_dry_run()
    assert messages and messages[-1][1] == "Plan error"
    assert str(plan) in messages[-1][2] and "sweep[0].step_deg" in messages[-1][2]

    # a good plan: the dry run (in a worker) gives counts, ETA and the path picture
    w.plan_panel.select_builtin("paper@5")
    w.request_dry_run()
    qtbot.waitUntil(lambda: w.plan_panel.last_dry_run is not None, timeout=10_000)
    dr = w.plan_panel.last_dry_run
    assert dr.points == 595 and dr.reachable == 561 and len(dr.unreachable) == 34
    assert dr.eta_s > 0 and "ETA" in w.plan_panel.summary.text()
    assert "arm separation" in w.plan_panel.unreachable.toPlainText()
    items = w.plan_panel.path.getPlotItem().listDataItems()
    route = items[0].getData()
    assert len(route[0]) == 561
    unreach = items[-1].getData()
    assert len(unreach[0]) == 34
    assert np.all(np.abs(unreach[0] - unreach[1]) < 6)  # too close arms


def test_plan_outside_limits(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    pp = w.plan_panel
    pp.kind.setCurrentIndex(1)  # grid
    pp.grid_thetas.setText("90")
    for wdg, v in zip(pp.grid_pi + pp.grid_pr, (1, 3, 1, 176, 179, 1), strict=True):
        wdg.setValue(v)  # every light-arm angle below the 5 deg soft limit
    w.start_run()
    assert w.run is None  # refused
    level, title, text = messages[-1]
    assert (level, title) == ("error", "Plan outside the limits")
    assert "no point is reachable" in text and "light 1 deg outside soft limits [5, 175]" in text

    # partly outside: one line in the plan tab (no pop-up over the plots) naming the points,
    # with the engine's count, and the run goes on with the rest
    for wdg, v in zip(pp.grid_pi + pp.grid_pr, (1, 31, 10, 150, 170, 20), strict=True):
        wdg.setValue(v)
    n_messages = len(messages)
    w.start_run()
    assert len(messages) == n_messages  # no message box
    text = pp.summary.text()
    assert "2 of 8 points are unreachable" in text and "#0 (theta 90, phi_i 1, phi_r 150)" in text
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=15_000)
    assert w.last_stop.exit_status == "success" and w.last_stop.points == 6
    qtbot.waitUntil(lambda: not w.run.active, timeout=10_000)


def test_log_panel_settings_and_calibration_tab(qtbot, tmp_path, messages):
    settings = QSettings(str(tmp_path / "s.ini"), QSettings.Format.IniFormat)
    w = MainWindow(settings=settings, message_fn=messages, session_dir=tmp_path)
    qtbot.addWidget(w)
    try:
        logging.getLogger("tests.gui").warning("a line for the log panel %d", 42)
        qtbot.waitUntil(
            lambda: any("a line for the log panel 42" in ln for ln in w.log_panel.lines()),
            timeout=2_000,
        )
        w.plan_panel.paper_step.setValue(2.5)
        w.plan_panel.paper_thetas.setText("60, 90")
        assert not any(b.isEnabled() for b in w.calibration_panel.buttons.values())  # none yet
    finally:
        w.shutdown()
    w2 = MainWindow(settings=QSettings(str(tmp_path / "s.ini"), QSettings.Format.IniFormat),
                    message_fn=messages, session_dir=tmp_path)  # fmt: skip
    qtbot.addWidget(w2)
    try:
        assert w2.plan_panel.paper_step.value() == 2.5
        assert w2.plan_panel.plan().thetas_deg == (60.0, 90.0)
    finally:
        w2.shutdown()


def test_calibration_sequence(qtbot, window, messages, tmp_path):
    """The guided steps on the simulated instrument: each stores a dated record."""
    from calibration.records import CalibrationStore

    w = window
    connect_simulated(qtbot, w)
    panel = w.calibration_panel
    assert panel.buttons["dark"].isEnabled()
    panel.buttons["dark"].click()
    qtbot.waitUntil(lambda: "done" in panel.results["dark"].text(), timeout=10_000)
    assert "dark_A" in panel.results["dark"].text()
    # the order of `calibrate all`: dark, mirror zero, then the reference corrected by it
    assert [panel.buttons[k].text()[:2] for k in ("dark", "mirror_zero", "reference")] == [
        "1.", "2.", "3.",
    ]  # fmt: skip
    panel.buttons["mirror_zero"].click()
    qtbot.waitUntil(lambda: "done" in panel.results["mirror_zero"].text(), timeout=20_000)
    panel.buttons["reference"].click()
    qtbot.waitUntil(lambda: "done" in panel.results["reference"].text(), timeout=10_000)
    recs = CalibrationStore(tmp_path / "data" / "calibrations").list(instrument="simulated")
    assert sorted(r.kind for r in recs) == ["dark", "mirror_zero", "reference"]
    zero = next(r for r in recs if r.kind == "mirror_zero")
    assert abs(zero.value("detector_zero_error_deg")) < 0.02  # the simulator's true zero is 0
    ref = next(r for r in recs if r.kind == "reference")
    assert ref.value("K_A") > 0 and ref.created in panel.results["reference"].text()
    qtbot.waitUntil(lambda: panel.table.rowCount() == 3, timeout=5_000)
    assert panel.table.item(0, 0).text() == "reference"  # newest first, with its date
    assert panel.table.item(0, 1).text() == ref.created
    assert not messages, messages.texts()
