"""Abort and EMERGENCY STOP act in every phase of the window (issue 24): connecting, a
calibration step, a run's preparation (its automatic dark and reference), running, paused,
replaying. Within 1 s of the press the lamp is off and the servos still, both read back from
the emulated devices (the real SimulatedInstrument: emulators behind real ports, real drivers),
nothing more is measured, no calibration step or run starts afterwards, and the run bar, the
run and the session say "aborted". The emergency stop does not park the arms, nor switch the
lamp on again."""

from __future__ import annotations

import time

import pytest

from app.gui.main_window import default_instrument_factory
from app.run.commands import SafeResult
from app.session import read_session
from calibration.records import CalibrationStore
from tests.gui.conftest import connect_simulated
from tests.gui.sessions import record_session

AXES = ("light", "detector")
WITHIN_S = 1.0


def press(qtbot, w, action: str) -> float:
    """Press Abort (Esc) or the EMERGENCY STOP button; returns the time of the press."""
    from PySide6.QtCore import Qt

    assert (w.act_abort if action == "abort" else w.estop_btn).isEnabled()
    t0 = time.monotonic()
    if action == "abort":
        qtbot.keyClick(w, Qt.Key.Key_Escape)
    else:
        w.estop_btn.click()
    assert time.monotonic() - t0 < 0.2  # the GUI thread is never blocked by a stop
    return t0


def servos_still(inst) -> bool:
    """No axis moving, read from the emulated servos' Moving register."""
    return all(inst.devices.bus.servo(a).read(122, 1)[0] == 0 for a in AXES)


def positions(inst) -> dict[str, int]:
    return {a: inst.devices.bus.servo(a).present_position() for a in AXES}


def lamp_off(inst) -> bool:
    return inst.devices.lamp.is_on is False


def wait_safe(qtbot, w, inst, t0: float, extra=lambda: True, phases=("idle",)) -> None:
    """Lamp off and servos still (read back from the emulators), nothing going on in the
    window, within WITHIN_S of the press."""

    def ended() -> bool:
        return w.phase() in phases and lamp_off(inst) and servos_still(inst) and extra()

    try:
        qtbot.waitUntil(ended, timeout=int(WITHIN_S * 1000) + 200)
    except Exception:
        raise AssertionError(
            f"not safe {time.monotonic() - t0:.2f} s after the press: phase {w.phase()}, "
            f"lamp on {inst.devices.lamp.is_on}, servos still {servos_still(inst)}, "
            f"extra {extra()}"
        ) from None
    took = time.monotonic() - t0
    assert took < WITHIN_S, f"ended {took:.2f} s after the press"


def stays_safe(qtbot, w, inst, points: int, still_at: dict | None, ms: int = 800) -> None:
    """Afterwards: the lamp stays off, nothing more is measured, no run or step starts, and
    (emergency stop) the arms stay where the stop left them: not parked."""
    deadline = time.monotonic() + ms / 1000
    while time.monotonic() < deadline:
        qtbot.wait(50)
        assert lamp_off(inst), "the lamp came on again"
        assert w.points_seen == points, "a point was measured after the stop"
        assert w.phase() == "idle", f"{w.phase()} after the stop"
        if still_at is not None:
            assert positions(inst) == still_at, "the arms moved after the emergency stop"


def check_halt_result(w, action: str) -> None:
    title, res = w.last_command
    assert title == ("Abort" if action == "abort" else "Emergency stop")
    assert isinstance(res, SafeResult) and res.lamp_off and res.motion_halted, res


ACTIONS = ("abort", "estop")


@pytest.fixture
def recorded(tmp_path):
    return record_session(tmp_path / "replay.h5", "paper@5")


# ------------------------------------------------------------------------------ connecting
@pytest.mark.parametrize("action", ACTIONS)
def test_stop_while_connecting(qtbot, window, action):
    """Pressed while the instrument connects: the instrument is made safe (lamp off and motion
    halted, read back) the moment it answers, before any poll or command."""
    w = window
    made = []

    def factory(simulated, config_path):
        inst = default_instrument_factory(simulated, config_path)
        made.append(inst)
        return inst

    w.instrument_factory = factory
    w.connect_instrument(True, "")
    assert w.phase() == "connecting"
    assert w.estop_btn.isEnabled() and w.act_abort.isEnabled()
    t0 = press(qtbot, w, action)
    qtbot.waitUntil(lambda: w.link is not None, timeout=15_000)
    connected_at = time.monotonic()
    inst = made[0]
    qtbot.waitUntil(lambda: w.last_command is not None, timeout=int(WITHIN_S * 1000))
    assert time.monotonic() - connected_at < WITHIN_S
    check_halt_result(w, action)
    assert lamp_off(inst) and servos_still(inst)
    assert "aborted" in w.state_label.text()
    assert w.last_abort.startswith("aborted while connecting" if action == "abort" else "emer")
    assert time.monotonic() - t0 < 15.0


# ------------------------------------------------------------------------------ calibrating
@pytest.mark.parametrize("action", ACTIONS)
def test_stop_during_a_calibration_step(qtbot, window, action):
    """The Calibration tab's reference step (lamp on, arms moving): the run bar shows it,
    and its Abort / EMERGENCY STOP end it, nothing stored."""
    w = window
    connect_simulated(qtbot, w)
    inst = w.link.instrument
    w.calibration_panel.buttons["reference"].click()
    # the run bar is not stale during the step: Abort on, Start off
    assert w.phase() == "calibrating"
    assert w.act_abort.isEnabled() and not w.act_start.isEnabled()
    w.update_status()
    assert "calibrating: calibration reference" in w.state_label.text()
    qtbot.waitUntil(lambda: inst.devices.lamp.is_on, timeout=10_000)
    t0 = press(qtbot, w, action)
    wait_safe(qtbot, w, inst, t0)
    still = positions(inst) if action == "estop" else None
    stays_safe(qtbot, w, inst, 0, still)
    assert CalibrationStore().latest("reference", inst.name) is None  # nothing stored
    assert "aborted" in w.state_label.text()
    assert "failed" in w.calibration_panel.results["reference"].text()
    assert w.act_start.isEnabled()


# ------------------------------------------------------------------------------ preparing
@pytest.mark.parametrize("action", ACTIONS)
def test_stop_while_a_run_is_prepared(qtbot, window, action):
    """A run's automatic calibration (no stored records: a dark, then a reference with the
    lamp on): the press ends the step running, the next one never starts, the run never
    starts, no point is measured."""
    w = window
    connect_simulated(qtbot, w)
    inst = w.link.instrument
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    assert w.phase() == "preparing"
    assert w.act_abort.isEnabled() and not w.act_start.isEnabled()
    qtbot.waitUntil(lambda: inst.devices.lamp.is_on, timeout=10_000)  # the reference's lamp
    prep = w.run_ctl.preparing
    assert prep is not None and prep.hook.engine is not None
    t0 = press(qtbot, w, action)
    still = None
    wait_safe(qtbot, w, inst, t0)
    if action == "estop":
        still = positions(inst)
    stays_safe(qtbot, w, inst, 0, still, ms=1500)
    assert w.run is None and w.last_stop is None  # the run never started
    assert prep.engine is None  # not even prepared: no session file
    assert not list((w.session_dir).glob("*.h5")) if w.session_dir.exists() else True
    assert CalibrationStore().latest("reference", inst.name) is None
    assert "aborted" in w.state_label.text() and "run not started" in w.state_label.text()
    assert w.act_start.isEnabled()


# ------------------------------------------------------------------------------ running
def _running(qtbot, w):
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 20, timeout=20_000)
    return w.link.instrument


def _after_run_stop(qtbot, w, inst, action, t0):
    eng = w.run.engine
    # within 1 s: the devices safe and the engine measuring nothing more (its stop document
    # follows the live estimator's final estimate of the points measured)
    wait_safe(
        qtbot, w, inst, t0, phases=("aborting", "idle"),
        extra=lambda: eng.state in ("aborting", "aborted") and eng.abort_requested is not None,
    )  # fmt: skip
    qtbot.wait(100)  # a point whose storing had begun before the press is stored by now
    measured = eng.progress().done
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=10_000)
    stop = w.last_stop
    assert stop.exit_status == "aborted"
    assert stop.points == measured  # nothing measured after the first second
    qtbot.wait(150)  # the documents already queued reach the window
    n = w.points_seen
    assert n == stop.points
    still = positions(inst) if action == "estop" else None
    stays_safe(qtbot, w, inst, n, still)
    assert w.run.state() == "aborted"
    w.update_status()
    assert w.state_label.text().strip().startswith(f"aborted: {n}/"), w.state_label.text()
    qtbot.waitUntil(lambda: w.run_closed, timeout=10_000)
    s = read_session(w.last_session_path)
    assert s.exit_status == "aborted" and len(s.points) == n
    if action == "estop":
        assert s.exit_reason == "emergency stop"


@pytest.mark.parametrize("action", ACTIONS)
def test_stop_while_running(qtbot, window, action):
    w = window
    inst = _running(qtbot, w)
    assert w.act_abort.isEnabled()
    t0 = press(qtbot, w, action)
    _after_run_stop(qtbot, w, inst, action, t0)


@pytest.mark.parametrize("action", ACTIONS)
def test_stop_while_paused(qtbot, window, action):
    w = window
    inst = _running(qtbot, w)
    w.pause_run()
    qtbot.waitUntil(lambda: w.run.state() == "paused", timeout=5_000)
    assert w.act_abort.isEnabled()
    # elapsed time stops while paused
    e1 = w.run.progress().elapsed_s
    qtbot.wait(400)
    assert w.run.progress().elapsed_s == pytest.approx(e1, abs=0.05)
    t0 = press(qtbot, w, action)
    _after_run_stop(qtbot, w, inst, action, t0)


# ------------------------------------------------------------------------------ replaying
@pytest.mark.parametrize("action", ACTIONS)
def test_stop_while_replaying(qtbot, window, action, recorded):
    """A session replayed while the instrument is connected with its lamp on: the press stops
    the replay where it is, switches the lamp off and halts the arms (read back)."""
    w = window
    connect_simulated(qtbot, w)
    inst = w.link.instrument
    w.instrument_ctl.lamp(True)
    qtbot.waitUntil(lambda: inst.devices.lamp.is_on and w.last_command is not None, timeout=10_000)
    w.open_session(recorded)
    qtbot.waitUntil(lambda: w.mode == "replay" and w.source is not None, timeout=10_000)
    w.play_timer.setInterval(200)
    w.play_btn.setChecked(True)
    qtbot.waitUntil(lambda: 0 < w.timeline.value() < w.timeline.maximum(), timeout=5_000)
    assert w.phase() == "replaying"
    w.update_status()
    assert w.state_label.text().strip().startswith("replaying:")  # not the last run's state
    t0 = press(qtbot, w, action)
    halted = ("Abort", "Emergency stop")
    wait_safe(qtbot, w, inst, t0, extra=lambda: (w.last_command or ("",))[0] in halted)
    check_halt_result(w, action)
    at = w.timeline.value()
    qtbot.wait(600)
    assert w.timeline.value() == at  # the replay does not go on
    assert lamp_off(inst)
    w.update_status()
    assert "aborted" in w.state_label.text()


def test_closing_the_window_while_a_run_is_prepared(qtbot, window):
    """Quit during the preparation's reference (lamp on): the step ends, no run starts, no
    session is written, and the window closes without waiting for a whole calibration."""
    w = window
    connect_simulated(qtbot, w)
    inst = w.link.instrument
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    lamp = inst.devices.lamp  # the emulated controller (the instrument closes with the window)
    qtbot.waitUntil(lambda: lamp.is_on, timeout=10_000)
    t0 = time.monotonic()
    w.shutdown()
    assert time.monotonic() - t0 < 10.0
    assert lamp.is_on is False
    assert w.run is None
    assert not (w.session_dir.exists() and list(w.session_dir.glob("*.h5")))
    assert CalibrationStore().latest("reference", inst.name) is None


def test_pause_while_a_run_is_prepared_then_abort(qtbot, window):
    """Space during the preparation's reference holds it (no reading taken, the run does not
    start); Abort then ends it as in any phase."""
    w = window
    connect_simulated(qtbot, w)
    inst = w.link.instrument
    w.plan_panel.select_builtin("paper@2")
    w.start_run()
    qtbot.waitUntil(lambda: inst.devices.lamp.is_on, timeout=10_000)
    assert w.act_pause.isEnabled()
    from PySide6.QtCore import Qt

    qtbot.keyClick(w, Qt.Key.Key_Space)
    prep = w.run_ctl.preparing
    qtbot.waitUntil(lambda: prep.hook.engine.state == "paused", timeout=5_000)
    w.update_status()
    assert w.state_label.text().strip() == "paused: the run's preparation"
    assert w.act_pause.text() == "Resume"
    qtbot.wait(500)
    assert w.phase() == "preparing" and w.run is None  # held: the run did not start
    t0 = press(qtbot, w, "abort")
    wait_safe(qtbot, w, inst, t0)
    stays_safe(qtbot, w, inst, 0, None)
    assert w.run is None and "run not started" in w.state_label.text()
