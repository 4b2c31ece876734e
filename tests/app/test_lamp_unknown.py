"""Safety messages that are true (issue 15, part 4): a Modbus outage of the real pymodbus lamp
emulator mid-run leaves the lamp on; the run must then say "lamp state unknown (could not switch
it off)" — in its stop reason, the session log and exit_reason — and exit nonzero (3), never
"stopped safely (lamp off, motion halted)". And a run that does switch the lamp off reads it
back before saying so."""

from __future__ import annotations

from app.commands.acquire import EXIT_LAMP_UNKNOWN, _report
from app.documents import PointDoc
from app.engine import LAMP_UNKNOWN
from app.plans import resolve_plan
from app.run.service import RunRequest, prepare_run
from app.run.sim_backend import SimulatedInstrument
from app.session import read_session
from calibration.records import CalibrationStore


def _run(tmp_path, outage_after: int | None):
    out = tmp_path / "s.h5"
    inst = SimulatedInstrument(acceptance_deg=30.0, noise_rel=0.0)
    with inst:
        emu = inst.devices.lamp
        plan = resolve_plan("paper@30")
        run = prepare_run(
            inst,
            RunRequest(plan, out, calibration="measure", estimate_every=0),
            store=CalibrationStore(tmp_path / "cal"),
            say=lambda _m: None,
        )
        seen = []

        def outage(doc):
            if isinstance(doc, PointDoc):
                seen.append(doc.plan_index)
                if len(seen) == outage_after:
                    emu.disconnect_for(60.0)  # the controller unreachable; the lamp stays on

        run.subscribe(outage)
        try:
            run.start()
            assert run.wait(120) in ("done", "failed")
        finally:
            run.close()
        lamp_on_after = emu.is_on
        stop = run.engine.stop_doc
        status = _report(stop, run.engine.state, out, run.writer)
    return stop, status, lamp_on_after, read_session(out)


def test_modbus_outage_says_lamp_state_unknown_and_exits_3(tmp_path, capsys):
    stop, status, lamp_on, s = _run(tmp_path, outage_after=3)
    assert lamp_on  # the lamp really is still on: no message may say otherwise
    assert stop.exit_status == "failed" and LAMP_UNKNOWN in stop.reason
    assert status == EXIT_LAMP_UNKNOWN == 3
    err = capsys.readouterr().err
    assert LAMP_UNKNOWN in err and "stopped safely" not in err and "lamp off," not in err
    assert LAMP_UNKNOWN in s.exit_reason and s.exit_status == "failed"
    msgs = [m for _, _, m in s.log]
    assert any(LAMP_UNKNOWN in m for m in msgs)
    assert not any("lamp off, motion halted" in m for m in msgs)


def test_normal_end_reads_the_lamp_back_off(tmp_path, capsys):
    stop, status, lamp_on, s = _run(tmp_path, outage_after=None)
    assert stop.exit_status == "success" and status == 0 and not lamp_on
