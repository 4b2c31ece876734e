"""Manual device commands run by the engine (issue 14): the status poll, lamp and torque
commands and the emergency stop go through :mod:`app.run.commands`, are serialised with runs and
calibration steps by the instrument's device owner, refused in one line where a run holds the
devices, emitted as documents, and the lamp off is read back from the controller. On the
simulated instrument: emulated devices behind the real drivers and wire protocols."""

from __future__ import annotations

import threading
import time

import pytest

from app.documents import LogDoc, PointDoc, StartDoc, StopDoc
from app.engine import LAMP_UNKNOWN, DevicesBusy
from app.plans import resolve_plan
from app.run.commands import DeviceCommands, SafeResult
from app.run.procedure import run_procedure
from app.run.sim_backend import SimulatedInstrument
from calibration import procedures as P
from drivers.errors import DeviceError


@pytest.fixture(scope="module")
def inst():
    with SimulatedInstrument(acceptance_deg=2.0, noise_rel=0.0) as i:
        yield i


@pytest.fixture
def docs() -> list:
    return []


@pytest.fixture
def commands(inst, docs) -> DeviceCommands:
    yield DeviceCommands(inst, subscribers=(docs.append,))
    inst.lamp.off()


def _run(inst, plan: str = "paper@2"):
    """A plain run of ``plan`` on the instrument's devices (owner taken at start)."""
    from app.engine import RunEngine

    eng = RunEngine(
        inst.gonio, inst.lamp, inst.detector, resolve_plan(plan), inst.run_settings(),
        owner=inst.owner,
    )  # fmt: skip
    seen = threading.Event()
    eng.subscribe(lambda d: seen.set() if isinstance(d, PointDoc) else None)
    return eng, seen


def test_a_status_poll_is_a_command_with_documents(commands, docs):
    st = commands.status()
    assert set(st["positions"]) >= {"light", "detector"} and st["lamp"].on is False
    assert "reading" in st and st["servo_errors"] == {k: 0 for k in st["servo_errors"]}
    assert isinstance(docs[0], StartDoc) and docs[0].plan_name == "command status"
    assert isinstance(docs[-1], StopDoc) and docs[-1].exit_status == "success"
    assert any(isinstance(d, LogDoc) and d.level == "debug" for d in docs)
    assert [d.seq for d in docs] == list(range(len(docs)))


def test_lamp_on_reads_back_and_lamp_off_is_read_back(inst, commands, docs):
    st = commands.lamp_on(0.5)
    assert st.on and inst.devices.lamp.is_on
    res = commands.lamp_off()
    assert isinstance(res, SafeResult) and res.lamp_off and res.ended == ""
    assert not inst.devices.lamp.is_on
    names = [d.plan_name for d in docs if isinstance(d, StartDoc)]
    assert names == ["command lamp on", "command lamp off"]
    msgs = [d.message for d in docs if isinstance(d, LogDoc)]
    assert "lamp off (read back)" in msgs


def test_lamp_on_during_a_run_is_refused_in_one_line(inst, commands):
    eng, seen = _run(inst)
    eng.start()
    try:
        assert seen.wait(10)
        with pytest.raises(DevicesBusy) as info:
            commands.lamp_on()
        text = str(info.value)
        assert text == (
            "the command lamp on refused: the run of plan paper owns the devices "
            "(wait for its end, or abort it)"
        )
        with pytest.raises(DevicesBusy):
            commands.status()
        with pytest.raises(DevicesBusy):
            commands.torque(False)
        assert eng.state == "running"  # the run goes on, untouched
    finally:
        eng.abort()
        eng.wait(20)
    assert eng.stop_doc.exit_status == "aborted"


def test_lamp_off_during_a_run_ends_it_then_reads_the_lamp_back(inst, commands):
    eng, seen = _run(inst)
    eng.start()
    assert seen.wait(10)
    assert inst.devices.lamp.is_on
    res = commands.lamp_off()
    assert res.lamp_off and res.ended == "the run of plan paper"
    assert eng.state == "aborted" and eng.stop_doc.exit_status == "aborted"
    assert eng.stop_doc.reason == "lamp switched off by the user"
    assert not inst.devices.lamp.is_on


def test_halt_during_a_run_stops_it_through_the_engine(inst, commands, docs):
    eng, seen = _run(inst)
    eng.start()
    assert seen.wait(10)
    res = commands.halt()
    assert res.lamp_off and res.motion_halted and res.errors == ()
    assert res.summary() == "lamp off (read back), motion halted, the run of plan paper ended"
    assert eng.stop_doc.exit_status == "aborted" and eng.stop_doc.reason == "emergency stop"
    assert not inst.devices.lamp.is_on
    assert inst.owner.engine is None
    assert any(isinstance(d, StartDoc) and d.plan_name == "command halt" for d in docs)


def test_commands_wait_for_each_other(inst, commands):
    """Two commands at once: the second waits for the first (never two on one port)."""
    order: list[str] = []
    gate = threading.Event()

    def slow(e):
        order.append("slow start")
        gate.wait(5)
        order.append("slow end")

    t = threading.Thread(target=lambda: commands._run("slow", slow, actuates=False))
    t.start()
    while not order:
        time.sleep(0.01)
    done = threading.Event()

    def poll() -> None:
        commands.status()
        order.append("status")
        done.set()

    t2 = threading.Thread(target=poll)
    t2.start()
    assert not done.wait(0.3)  # held by the slow command
    gate.set()
    t.join(5)
    t2.join(5)
    assert order == ["slow start", "slow end", "status"]


def test_a_run_is_refused_while_a_calibration_holds_the_devices(inst):
    started, release = threading.Event(), threading.Event()

    def dark(i):
        started.set()
        release.wait(10)
        return P.run_dark(i)

    t = threading.Thread(target=lambda: run_procedure(inst, "dark", dark))
    t.start()
    try:
        assert started.wait(10)
        eng, _ = _run(inst, "paper@30")
        with pytest.raises(DevicesBusy, match="refused: calibration dark owns the devices"):
            eng.start()
        assert eng.state == "idle"
    finally:
        release.set()
        t.join(20)
    assert inst.owner.engine is None


def test_a_lamp_off_the_controller_does_not_confirm_says_lamp_state_unknown(inst, commands):
    commands.lamp_on()
    inst.devices.lamp.disconnect_for(4.0)  # the controller unreachable: the lamp stays on
    try:
        with pytest.raises(DeviceError, match=LAMP_UNKNOWN.replace("(", r"\(").replace(")", r"\)")):
            commands.lamp_off()
        assert inst.devices.lamp.is_on  # no message said otherwise
    finally:
        deadline = time.monotonic() + 10
        while not inst.devices.lamp.serving and time.monotonic() < deadline:
            time.sleep(0.05)
    assert commands.lamp_off().lamp_off and not inst.devices.lamp.is_on


def test_bad_intensity_is_one_line(commands):
    from common.errors import InputError

    with pytest.raises(InputError, match=r"^lamp intensity 1.5: must be in 0 … 1$"):
        commands.lamp_on(1.5)
