"""The window reaches the devices only through the engine (issue 14): the status poll, the
lamp and torque buttons and the emergency stop are the engine's device commands, results
back by queued signals; a lamp on during a run is refused in one line, a lamp off is read back
from the controller. The real simulated instrument: emulators behind the real drivers."""

from __future__ import annotations

import time

from app.documents import StartDoc, StopDoc
from app.engine import DevicesBusy
from app.run.commands import SafeResult
from drivers.base import LampStatus
from tests.gui.conftest import connect_simulated


def test_the_status_poll_goes_through_the_engine(qtbot, window):
    w = window
    connect_simulated(qtbot, w)
    docs: list = []
    w.link.commands.subscribers.append(docs.append)
    qtbot.waitUntil(
        lambda: any(isinstance(d, StopDoc) and d.exit_status == "success" for d in docs),
        timeout=5_000,
    )
    starts = [d.plan_name for d in docs if isinstance(d, StartDoc)]
    assert starts and set(starts) == {"command status"}
    panel = w.instrument_panel
    qtbot.waitUntil(lambda: panel.axis_labels["light"].text().endswith("deg"), timeout=5_000)
    assert panel.lamp_label.text().startswith("off")


def test_lamp_buttons_switch_the_lamp_and_lamp_off_is_read_back(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    emu = w.link.instrument.devices.lamp
    panel = w.instrument_panel
    qtbot.waitUntil(panel.lamp_on.isEnabled, timeout=5_000)
    panel.lamp_on.click()
    qtbot.waitUntil(lambda: w.last_command is not None, timeout=5_000)
    title, result = w.last_command
    assert title == "Lamp" and isinstance(result, LampStatus) and result.on
    assert emu.is_on
    qtbot.waitUntil(lambda: panel.lamp_label.text().startswith("on"), timeout=5_000)

    w.last_command = None
    panel.lamp_off.click()
    qtbot.waitUntil(lambda: w.last_command is not None, timeout=5_000)
    title, result = w.last_command
    assert isinstance(result, SafeResult) and result.lamp_off and result.errors == ()
    assert not emu.is_on  # the controller says off: the read-back was true
    qtbot.waitUntil(lambda: panel.lamp_label.text().startswith("off"), timeout=5_000)
    assert not [m for m in messages if m[0] == "error"], messages.texts()


def test_lamp_on_from_the_gui_during_a_run_is_refused(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 5, timeout=15_000)
    # the buttons are disabled during a run, but the engine is what refuses
    w.instrument_panel.lamp_requested.emit(True)
    w.instrument_panel.torque_requested.emit(False)
    qtbot.waitUntil(lambda: len([m for m in messages if m[0] == "warning"]) >= 2, timeout=5_000)
    refusals = [m for m in messages if m[0] == "warning"]
    assert {t for _, t, _ in refusals} == {"Lamp", "Torque"}
    for _, _, text in refusals:
        assert "refused: the run of plan paper@2 owns the devices" in text
        assert "\n" not in text
    assert isinstance(w.last_command[1], DevicesBusy)
    assert w.run.state() == "running"  # the run went on
    assert w.link.instrument.devices.lamp.is_on
    w.abort_run()
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=10_000)
    assert w.last_stop.exit_status == "aborted"
    assert not [m for m in messages if m[0] == "error"], messages.texts()


def test_emergency_stop_during_a_run_goes_through_the_engine(qtbot, window, messages):
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 5, timeout=15_000)
    t0 = time.monotonic()
    w.estop_btn.click()
    assert time.monotonic() - t0 < 0.2  # the GUI thread is not blocked by the stop
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=10_000)
    assert w.last_stop.exit_status == "aborted" and w.last_stop.reason == "emergency stop"
    qtbot.waitUntil(lambda: w.last_command is not None, timeout=10_000)
    title, result = w.last_command
    assert title == "Emergency stop" and isinstance(result, SafeResult)
    assert result.lamp_off and result.motion_halted and result.ended == "the run of plan paper@2"
    assert not w.link.instrument.devices.lamp.is_on
    qtbot.waitUntil(w.act_start.isEnabled, timeout=5_000)
    assert not [m for m in messages if m[0] == "error"], messages.texts()


def test_during_a_run_the_status_comes_from_its_documents(qtbot, window, messages):
    """No status command while a run holds the devices, even with the Instrument tab shown: the
    panel shows the run's point documents (issue 24: no engine and thread built a second)."""
    w = window
    connect_simulated(qtbot, w)
    docs: list = []
    w.link.commands.subscribers.append(docs.append)
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 5, timeout=15_000)
    # the status command of the connection may have reached the subscriber after it was
    # added; the run holds the devices now, so from here on any command would be during it
    docs.clear()
    w.tabs.setCurrentIndex(0)  # the Instrument tab: status every 3 s when idle
    panel = w.instrument_panel
    qtbot.waitUntil(lambda: "(from the run's documents)" in panel.updated.text(), timeout=5_000)
    n = w.points_seen
    qtbot.wait(3500)
    assert w.points_seen > n and w.run.state() == "running"
    assert not [d for d in docs if isinstance(d, StartDoc) and d.plan_name == "command status"]
    assert panel.axis_labels["light"].text().endswith("deg")
    w.abort_run()
    qtbot.waitUntil(lambda: w.run_closed, timeout=30_000)
    # idle again: the devices are read by one status command (after the run, then at the rate)
    qtbot.waitUntil(
        lambda: any(isinstance(d, StartDoc) and d.plan_name == "command status" for d in docs),
        timeout=10_000,
    )
    assert not [m for m in messages if m[0] == "error"], messages.texts()
