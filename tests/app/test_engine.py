"""Run engine: states, pause/resume at point boundaries, abort, device faults, the stream."""

from __future__ import annotations

import threading
import time

import pytest

from app.documents import STATUS_OK, STATUS_OVERFLOW, LogDoc, PointDoc, StartDoc, StopDoc
from app.engine import RunEngine, RunSettings
from app.plans import Limits, check_plan, paper_plan
from tests.app.devices_for_tests import Det, Gonio, Lamp, expected_signal

PLAN = paper_plan(30.0)  # phi = 30..150: 10 pairs on the lower side, all reachable


def make(plan=PLAN, gonio=None, lamp=None, det=None, **kw):
    gonio = gonio or Gonio()
    lamp = lamp or Lamp()
    det = det or Det(gonio)
    settings = RunSettings(settle_s=0.0, dark_a=1e-9, **kw)
    return RunEngine(gonio, lamp, det, plan, settings), gonio, lamp, det


class Recorder:
    def __init__(self) -> None:
        self.docs = []
        self.lock = threading.Lock()

    def __call__(self, doc) -> None:
        with self.lock:
            self.docs.append(doc)

    def points(self):
        return [d for d in self.docs if isinstance(d, PointDoc)]


def test_full_run_stream_and_devices():
    eng, gonio, lamp, det = make()
    rec = Recorder()
    eng.subscribe(rec)
    stop = eng.run(timeout=10)
    assert eng.state == "done"
    assert stop.exit_status == "success" and stop.reason == ""
    assert isinstance(rec.docs[0], StartDoc) and isinstance(rec.docs[-1], StopDoc)
    assert [d.seq for d in rec.docs] == list(range(len(rec.docs)))
    assert all(d.uid == eng.uid for d in rec.docs)
    pts = rec.points()
    assert len(pts) == len(PLAN) == 10 == stop.points
    assert sorted(p.plan_index for p in pts) == list(range(10))
    for p in pts:
        plan_pt = PLAN.points[p.plan_index]
        assert p.commanded == {
            "tilt": 90.0,
            "light": plan_pt.phi_i_deg,
            "detector": plan_pt.phi_r_deg,
        }
        assert p.measured["light"] == pytest.approx(plan_pt.phi_i_deg + 0.01)
        assert p.signal_a == pytest.approx(expected_signal(plan_pt.phi_i_deg, plan_pt.phi_r_deg))
        assert p.net_a == pytest.approx(p.signal_a - 1e-9)
        assert p.lamp_output == pytest.approx(0.98)
        assert p.status == STATUS_OK
    # lamp on before the first point, off at the end; the arms parked last
    assert lamp.history == ["on", "off"] and not lamp.is_on
    assert gonio.moves[-1] == {"light": 20.0, "detector": 160.0}
    prog = eng.progress()
    assert (prog.done, prog.total, prog.eta_s) == (10, 10, 0.0)


def test_critical_subscriber_runs_first_and_errors_of_others_are_logged():
    eng, *_ = make()
    order = []

    def viewer(doc):
        order.append(("viewer", doc.seq))
        if isinstance(doc, PointDoc):
            raise RuntimeError("plot broke")

    def writer(doc):
        order.append(("writer", doc.seq))

    eng.subscribe(viewer)
    eng.subscribe(writer, critical=True)  # subscribed later, still called first
    rec = Recorder()
    eng.subscribe(rec)
    stop = eng.run(timeout=10)
    assert stop.exit_status == "success"
    seqs = sorted({s for _, s in order})
    for s in seqs:
        names = [n for n, q in order if q == s]
        assert names[0] == "writer"
    assert len(eng.subscriber_errors) == 10  # one per point
    warnings = [d for d in rec.docs if isinstance(d, LogDoc) and "plot broke" in d.message]
    assert len(warnings) == 1 and warnings[0].level == "warning"


def test_pause_and_resume_at_point_boundaries():
    eng, *_ = make()
    rec = Recorder()

    def pauser(doc):
        if isinstance(doc, PointDoc) and len(rec.points()) == 3:
            eng.pause()

    eng.subscribe(rec)
    eng.subscribe(pauser)
    eng.start()
    deadline = time.monotonic() + 5
    while eng.state != "paused" and time.monotonic() < deadline:
        time.sleep(0.005)
    assert eng.state == "paused"
    time.sleep(0.1)
    assert len(rec.points()) == 3  # nothing measured while paused
    eng.resume()
    assert eng.wait(10) == "done"
    assert len(rec.points()) == 10
    msgs = [d.message for d in rec.docs if isinstance(d, LogDoc)]
    assert "paused" in msgs and "resumed" in msgs


def test_abort_switches_lamp_off_and_parks():
    eng, gonio, lamp, _ = make()
    rec = Recorder()

    def aborter(doc):
        if isinstance(doc, PointDoc) and len(rec.points()) == 4:
            eng.abort("operator pressed stop")

    eng.subscribe(rec)
    eng.subscribe(aborter)
    stop = eng.run(timeout=10)
    assert eng.state == "aborted"  # the state says what happened
    assert stop.exit_status == "aborted" and stop.reason == "operator pressed stop"
    assert len(rec.points()) == 4 == stop.points
    assert not lamp.is_on and lamp.history[-1] == "off"
    assert gonio.moves[-1] == {"light": 20.0, "detector": 160.0}


def test_emergency_stop_halts_without_parking():
    eng, gonio, lamp, _ = make()
    rec = Recorder()

    def stopper(doc):
        if isinstance(doc, PointDoc) and len(rec.points()) == 3:
            eng.emergency_stop()

    eng.subscribe(rec)
    eng.subscribe(stopper)
    stop = eng.run(timeout=10)
    assert stop.exit_status == "aborted" and stop.reason == "emergency stop"
    assert len(rec.points()) == 3 == stop.points
    assert not lamp.is_on
    assert gonio.stops >= 1
    assert gonio.moves[-1] != {"light": 20.0, "detector": 160.0}  # not parked


def test_abort_while_paused():
    eng, gonio, lamp, _ = make()
    rec = Recorder()
    eng.subscribe(rec)

    def pauser(doc):
        if isinstance(doc, PointDoc) and len(rec.points()) == 2:
            eng.pause()

    eng.subscribe(pauser)
    eng.start()
    deadline = time.monotonic() + 5
    while eng.state != "paused" and time.monotonic() < deadline:
        time.sleep(0.005)
    eng.abort()
    assert eng.wait(10) == "aborted"
    assert eng.stop_doc.exit_status == "aborted" and len(rec.points()) == 2
    assert not lamp.is_on


@pytest.mark.parametrize("where", ["detector", "goniometer", "lamp"])
def test_device_error_is_a_safe_stop(where):
    gonio = Gonio(fail_on_move=5 if where == "goniometer" else None)
    lamp = Lamp(fault_after_status=5 if where == "lamp" else None)
    det = Det(gonio, fail_on_read=5 if where == "detector" else None)
    eng, *_ = make(gonio=gonio, lamp=lamp, det=det)
    rec = Recorder()
    eng.subscribe(rec)
    stop = eng.run(timeout=10)
    assert eng.state == "failed"
    assert stop.exit_status == "failed" and stop.reason.startswith(where)
    assert len(rec.points()) == 5  # the failed point is never published
    assert not lamp.is_on and gonio.stops >= 1
    # no parking after a fault: the last commanded move is a plan point
    assert set(gonio.moves[-1]) == {"tilt", "light", "detector"}


def test_critical_subscriber_failure_stops_the_run():
    eng, gonio, lamp, _ = make()
    rec = Recorder()

    def writer(doc):
        if isinstance(doc, PointDoc) and doc.plan_index >= 0 and len(rec.points()) == 3:
            raise OSError(28, "No space left on device")

    eng.subscribe(writer, critical=True)
    eng.subscribe(rec)
    stop = eng.run(timeout=10)
    assert eng.state == "failed"
    assert "session writer" in stop.reason and "No space left" in stop.reason
    assert len(rec.points()) == 3  # the point that failed to store is not shown
    assert not lamp.is_on and gonio.stops >= 1


def test_skip_set_and_overflow_status():
    gonio = Gonio()
    det = Det(gonio, overflow_on_read=0)
    eng, *_ = make(det=det, gonio=gonio, skip=frozenset({0, 1, 2}))
    rec = Recorder()
    eng.subscribe(rec)
    stop = eng.run(timeout=10)
    pts = rec.points()
    assert stop.exit_status == "success" and len(pts) == 7
    assert {p.plan_index for p in pts} == set(range(3, 10))
    assert pts[0].status == STATUS_OVERFLOW and all(p.status == STATUS_OK for p in pts[1:])
    assert rec.docs[0].resumed and rec.docs[0].to_do == 7


def test_unreachable_points_are_logged_not_measured():
    plan = paper_plan(10.0)
    limits = Limits(min_separation_deg=25.0)
    check = check_plan(plan, limits)
    eng, *_ = make(plan=plan, limits=limits)
    rec = Recorder()
    eng.subscribe(rec)
    eng.run(timeout=20)
    assert len(rec.points()) == len(check.reachable) < len(plan)
    logged = [d.message for d in rec.docs if isinstance(d, LogDoc) and "unreachable" in d.message]
    assert logged and logged[0].startswith(f"{len(check.unreachable)} unreachable")
    assert "arm separation" in logged[0]


def test_route_never_crosses_the_arms_on_the_device():
    # both sides: the engine's route changes side once, and the device refuses that move
    from app.plans.model import HalfVectorSweep, Plan

    plan = Plan("both", (HalfVectorSweep((90.0,), 30.0, "both"),))
    eng, gonio, lamp, _ = make(plan=plan)
    stop = eng.run(timeout=10)
    assert stop.exit_status == "failed" and "separation" in stop.reason
    assert len(gonio.moves) == 10  # the whole lower side was measured before the refusal
    assert not lamp.is_on


def test_start_twice_is_refused():
    eng, *_ = make()
    eng.run(timeout=10)
    with pytest.raises(RuntimeError):
        eng.start()


def test_an_abort_as_the_engine_pauses_is_never_lost():
    """Pause, then Abort at once (while the engine is logging "paused"), many times: every run
    ends aborted at once, the lamp off (an abort given while the pause's lock was free must
    not be lost: the engine would stay 'aborting' for ever)."""
    for k in range(40):
        eng, gonio, lamp, _ = make()
        rec = Recorder()
        eng.subscribe(rec)

        def pauser(doc, eng=eng, rec=rec, k=k):
            if isinstance(doc, PointDoc) and len(rec.points()) == 1 + k % 3:
                eng.pause()
                if k % 2:
                    threading.Thread(target=eng.abort).start()

        eng.subscribe(pauser)
        eng.start()
        deadline = time.monotonic() + 5
        while eng.state not in ("paused", "aborting", "aborted") and time.monotonic() < deadline:
            time.sleep(0.0005)
        eng.abort()
        assert eng.wait(5) == "aborted", k
        assert not lamp.is_on
