"""Calibration procedures run by the engine (issue 14): they emit documents, and abort, safe
stop and lamp off apply to them; the GUI and `calibrate all` share one order."""

from __future__ import annotations

import threading
import time

import pytest

from app.documents import LogDoc, StartDoc, StopDoc
from app.run.procedure import SEQUENCE, ProcedureAborted, ProcedureEngine, run_procedure
from app.run.sim_backend import SimulatedInstrument
from calibration import procedures as P
from drivers.errors import DeviceError


@pytest.fixture(scope="module")
def inst():
    with SimulatedInstrument(acceptance_deg=1.0) as i:
        yield i


def test_a_procedure_run_by_the_engine_emits_documents(inst):
    docs = []
    rec = run_procedure(inst, "dark", P.run_dark, subscribers=(docs.append,))
    assert rec.kind == "dark" and rec.value("dark_A") > 0
    assert isinstance(docs[0], StartDoc) and docs[0].plan_name == "calibration dark"
    assert isinstance(docs[-1], StopDoc) and docs[-1].exit_status == "success"
    assert any(isinstance(d, LogDoc) and "calibration dark: done" in d.message for d in docs)
    assert [d.seq for d in docs] == list(range(len(docs)))
    assert inst.lamp.status().on is False


def test_abort_stops_a_procedure_lamp_off(inst):
    engines: list[ProcedureEngine] = []
    started = threading.Event()

    def reference(i):
        started.set()
        return P.run_reference(i)

    def abort_soon() -> None:
        started.wait(10)
        while not engines:
            pass
        engines[0].abort("stop")

    t = threading.Thread(target=abort_soon)
    t.start()
    with pytest.raises(ProcedureAborted, match="stop"):
        run_procedure(inst, "reference", reference, on_engine=engines.append)
    t.join(10)
    assert engines[0].stop_doc.exit_status == "aborted"
    assert inst.lamp.status().on is False
    assert type(inst.sample).__name__ == "ProfileSample"  # the sample is back in the beam


def test_a_device_fault_is_a_safe_stop(inst):
    inst.devices.lamp.open_interlock()
    try:
        with pytest.raises(DeviceError):
            run_procedure(inst, "reference", P.run_reference)
    finally:
        inst.devices.lamp.close_interlock()
    assert inst.lamp.status().on is False


def test_one_order_for_the_gui_and_calibrate_all():
    from app.gui.calibration_panel import STEPS

    assert tuple(k for k, *_ in STEPS) == SEQUENCE == ("dark", "mirror_zero", "reference")


def test_a_procedure_that_cannot_switch_the_lamp_off_is_not_a_success(inst):
    """The one end-of-run handler (issue 14, D4): a procedure that ends with the lamp
    unreachable fails with the lamp-unknown reason, as a run does (it used to say success)."""
    from app.engine import LAMP_UNKNOWN

    def dark_then_outage(i):
        rec = P.run_dark(i)
        inst.devices.lamp.disconnect_for(OUTAGE_S)  # the controller unreachable at the end
        return rec

    engines: list[ProcedureEngine] = []
    with pytest.raises(DeviceError, match="lamp state unknown"):
        run_procedure(inst, "dark", dark_then_outage, on_engine=engines.append)
    stop = engines[0].stop_doc
    assert stop.exit_status == "failed" and LAMP_UNKNOWN in stop.reason
    assert engines[0].record is not None  # measured, but never reported as a clean end
    deadline = time.monotonic() + OUTAGE_S + 5.0
    while not inst.devices.lamp.serving and time.monotonic() < deadline:
        time.sleep(0.05)  # the controller comes back
    assert inst.lamp.status().on is False


#: long enough for the engine's lamp-off attempts (end of run, then the safe stop) to fail
OUTAGE_S = 4.0
