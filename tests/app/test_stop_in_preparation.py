"""A stop given while a run is prepared (its automatic dark and reference before the first
point, issue 24) is honoured: by the instrument's halt (the GUI's EMERGENCY STOP, the engine's
device command) between two steps as well as in one, by an abort of the preparation, and by
Ctrl-C of ``microbrdf acquire``. Nothing after the stop: no further calibration step, no run,
no point, the lamp off (read back from the emulated controller), the arms not parked by an
emergency stop. The real simulated instrument (emulators behind real ports, real drivers)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.plans import resolve_plan
from app.run.commands import DeviceCommands
from app.run.procedure import ProcedureAborted, StepHook, run_procedure
from app.run.service import RunRequest, prepare_run
from app.run.sim_backend import SimulatedInstrument
from app.session import read_session
from calibration import procedures as P
from calibration.records import CalibrationStore

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def inst():
    with SimulatedInstrument(acceptance_deg=10.0) as i:
        yield i


def test_a_stopped_sequence_starts_no_further_step(inst):
    hook = StepHook()
    started: list = []
    run_procedure(inst, "dark", P.run_dark, hook=hook, on_engine=started.append)
    hook.abort("operator pressed Abort")
    with pytest.raises(ProcedureAborted, match="not started"):
        run_procedure(inst, "reference", P.run_reference, hook=hook, on_engine=started.append)
    assert [e.kind for e in started] == ["dark"]  # the reference engine was never made
    assert inst.devices.lamp.is_on is False


def test_an_abort_during_the_last_device_command_is_not_a_success(inst):
    """The procedure's last command runs while the abort comes: the step ends aborted (its
    record dropped), not 'done'."""
    hook = StepHook()

    def dark_then_abort(i):
        rec = P.run_dark(i)
        hook.abort("pressed during the last read")
        return rec

    with pytest.raises(ProcedureAborted):
        run_procedure(inst, "dark", dark_then_abort, hook=hook)


@pytest.mark.parametrize("when", ["dark", "reference"])
def test_halt_while_a_run_is_prepared_ends_the_preparation(inst, tmp_path, when):
    """The instrument's halt (EMERGENCY STOP) during the dark (lamp off) or the reference (lamp
    on): that step ends, the other never starts, no session is written, the arms stay where the
    stop left them."""
    store = CalibrationStore(tmp_path / "cal")
    out = tmp_path / "s.h5"
    request = RunRequest(resolve_plan("paper@10"), out, estimate_every=0)
    result: dict = {}

    def prepare():
        try:
            result["run"] = prepare_run(inst, request, store=store)
        except BaseException as exc:  # noqa: BLE001 - what the test looks at
            result["error"] = exc

    t = threading.Thread(target=prepare)
    t.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        act = inst.owner.activity
        eng = act.engine if act is not None else None
        if eng is not None and eng.kind == when and eng.state == "running":
            if when == "dark" or inst.devices.lamp.is_on:
                break
        time.sleep(0.002)
    else:
        pytest.fail(f"the preparation's {when} step was not seen")
    t0 = time.monotonic()
    res = DeviceCommands(inst).halt()
    assert res.lamp_off and res.motion_halted
    t.join(10)
    assert time.monotonic() - t0 < 1.0
    assert isinstance(result.get("error"), ProcedureAborted), result
    assert inst.devices.lamp.is_on is False
    at = {a: inst.devices.bus.servo(a).present_position() for a in ("light", "detector")}
    time.sleep(0.3)
    assert {a: inst.devices.bus.servo(a).present_position() for a in at} == at  # not parked
    assert not out.exists()  # no session, no run
    assert store.latest("reference", inst.name) is None
    assert inst.owner.activity is None and inst.owner.engine is None


def test_a_stop_after_the_calibration_marks_the_session_aborted(inst, tmp_path):
    """Pressed when the records are made but before the start: the run starts aborted, ends at
    its first checkpoint (the lamp never on), and its session says so."""
    store = CalibrationStore(tmp_path / "cal")
    hook = StepHook("the run's preparation")
    out = tmp_path / "s.h5"
    run = prepare_run(
        inst, RunRequest(resolve_plan("paper@10"), out, estimate_every=0, hook=hook), store=store
    )
    hook.emergency_stop("emergency stop")
    lamp_seen_on = []
    run.subscribe(lambda doc: lamp_seen_on.append(inst.devices.lamp.is_on))
    run.start()
    assert run.wait(10) == "aborted"
    run.close()
    assert run.engine.stop_doc.exit_status == "aborted" and run.engine.stop_doc.points == 0
    assert not any(lamp_seen_on) and inst.devices.lamp.is_on is False
    s = read_session(out)
    assert s.exit_status == "aborted" and s.exit_reason == "emergency stop" and len(s.points) == 0


def test_ctrl_c_while_acquire_prepares(tmp_path):
    """Ctrl-C during the automatic calibration (real speed: ~10 s of dark and reference):
    exit 130 with one line, lamp off, no run, no session."""
    out = tmp_path / "c.h5"
    env = dict(os.environ, MICROBRDF_DATA_DIR=str(tmp_path / "data"), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--speed", "real",
         "--step-deg", "10", "--out", str(out), "--no-progress"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "measuring them" in line or not line:
                break
        assert "measuring them" in lines[-1], lines
        time.sleep(1.0)  # inside the dark (or the reference)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rest, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "while the run was prepared: lamp off, no run started" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "run success" not in rest and "points measured" not in rest
    assert not out.exists()
    assert took < 5.0  # the step ends at its next device command, then the process


def test_abort_at_real_speed_cuts_the_move_short():
    """Real servo speed: an abort during a calibration step's move (lamp on) does not wait for
    the move's end: the move is cut, the lamp is off at once (read back from the emulated
    controller), then the arms are parked."""
    with SimulatedInstrument(speed="real", acceptance_deg=2.0) as inst:
        hook = StepHook()
        engines: list = []
        errors: list = []

        def step():
            try:
                run_procedure(
                    inst, "reference", P.run_reference, hook=hook, on_engine=engines.append
                )
            except ProcedureAborted as exc:
                errors.append(exc)

        t = threading.Thread(target=step)
        t.start()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if inst.devices.lamp.is_on and engines and engines[0]._in_move:
                break
            time.sleep(0.002)
        else:
            pytest.fail("no move with the lamp on was seen")
        t0 = time.monotonic()
        hook.abort("operator pressed Abort")
        while inst.devices.lamp.is_on and time.monotonic() - t0 < 2:
            time.sleep(0.002)
        lamp_off_s = time.monotonic() - t0
        t.join(20)
        assert lamp_off_s < 0.5, f"lamp off {lamp_off_s:.2f} s after the abort"
        assert errors and engines[0].stop_doc.exit_status == "aborted"
        assert inst.devices.lamp.is_on is False
        pos = inst.gonio.positions()  # parked after the cut move (an abort parks)
        assert pos["light"] == pytest.approx(20.0, abs=0.5)
        assert pos["detector"] == pytest.approx(160.0, abs=0.5)


@pytest.mark.parametrize("where", ["run", "calibration"])
def test_abort_during_a_long_lamp_warm_up_switches_it_off_at_once(where):
    """A lamp that takes long to warm up (30 s time constant, real clock): an abort while the
    run or a calibration step waits for it does not wait for the warm-up."""
    from app.engine import RunEngine
    from drivers.sim.serve import simulator_base

    base = simulator_base(speed="real", overrides={"lamp_warmup_tau_s": 30.0})
    with SimulatedInstrument(base=base, acceptance_deg=10.0) as inst:
        if where == "run":
            eng = RunEngine(
                inst.gonio, inst.lamp, inst.detector, resolve_plan("paper@10"),
                inst.run_settings(lamp_timeout_s=300.0), owner=inst.owner,
            )  # fmt: skip
            eng.start()
            stop = eng.abort
        else:
            hook = StepHook()
            outcome: list = []

            def step():
                try:
                    outcome.append(run_procedure(inst, "reference", P.run_reference, hook=hook))
                except BaseException as exc:  # noqa: BLE001 - what the test looks at
                    outcome.append(exc)

            t = threading.Thread(target=step)
            t.start()
            stop = hook.abort
        deadline = time.monotonic() + 20
        while not inst.devices.lamp.is_on and time.monotonic() < deadline:
            time.sleep(0.005)
        assert inst.devices.lamp.is_on
        time.sleep(0.5)  # warming up
        t0 = time.monotonic()
        stop("operator pressed Abort")
        while inst.devices.lamp.is_on and time.monotonic() - t0 < 5:
            time.sleep(0.002)
        took = time.monotonic() - t0
        if where == "run":
            assert eng.wait(20) == "aborted" and eng.stop_doc.points == 0
        else:
            t.join(20)
            assert not t.is_alive() and isinstance(outcome[0], ProcedureAborted), outcome
        assert took < 0.5, f"lamp off {took:.2f} s after the abort"
        assert inst.devices.lamp.is_on is False


def test_emergency_stop_while_an_abort_parks_stops_the_arms_there():
    """Real servo speed: Abort (the arms start to park), then EMERGENCY STOP: the parking
    stops where it is (no error), the lamp stays off."""
    from app.documents import LogDoc
    from app.engine import RunEngine

    with SimulatedInstrument(speed="real", acceptance_deg=10.0) as inst:
        eng = RunEngine(
            inst.gonio, inst.lamp, inst.detector, resolve_plan("paper@10"),
            inst.run_settings(park={"light": 60.0, "detector": 120.0}), owner=inst.owner,
        )  # fmt: skip
        logs: list = []
        eng.subscribe(lambda d: logs.append(d) if isinstance(d, LogDoc) else None)
        eng.start()
        deadline = time.monotonic() + 30
        while eng.progress().done < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        eng.abort("operator pressed Abort")
        servo = inst.devices.bus.servo("light")
        axis = inst.config.goniometer.axis("light")

        def parking() -> bool:  # the servo's goal is the park angle and it is on its way
            goal = axis.to_deg(servo.value("goal_position"))
            return abs(goal - 60.0) < 0.1 and servo.read(122, 1)[0] != 0

        while not parking() and time.monotonic() < deadline:
            time.sleep(0.002)
        assert parking() and not inst.devices.lamp.is_on  # the lamp off first, then parking
        res = DeviceCommands(inst).halt()
        assert res.lamp_off and res.motion_halted
        assert eng.wait(10) == "aborted"
        pos = inst.gonio.positions()
        assert abs(pos["light"] - 60.0) > 0.5  # stopped on its way, not parked
        assert inst.devices.lamp.is_on is False
        assert not [d for d in logs if d.level == "error"], [d.message for d in logs]
        assert any("parking stopped by the emergency stop" in d.message for d in logs), [
            d.message for d in logs
        ]
