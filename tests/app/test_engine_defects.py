"""Defects of the run engine found in the issue-14 review, each with a test that failed before
its fix: sequence numbers taken outside the dispatch lock, an estimate published after the stop
document, the commanded tilt stored as measured, lamp readiness judged in three places."""

from __future__ import annotations

import math
import threading
import time

import pytest

from app.documents import EstimateDoc, PointDoc, StopDoc
from app.engine import RunEngine, RunSettings
from app.plans import paper_plan
from drivers.base import LampStatus, check_lamp, lamp_problem
from drivers.errors import DeviceError
from tests.app.devices_for_tests import Det, Gonio, Lamp

PLAN = paper_plan(10.0)  # 136 points on the lower side


class SlowLogger:
    """Records documents in delivery order; an estimate document keeps the dispatch lock a
    moment (as a session flush does), so another thread's document is ready meanwhile."""

    def __init__(self) -> None:
        self.docs = []

    def __call__(self, doc) -> None:
        self.docs.append(doc)
        if isinstance(doc, EstimateDoc):
            time.sleep(0.0005)


def test_sequence_numbers_unique_and_in_delivery_order_under_threads():
    gonio = Gonio()
    eng = RunEngine(gonio, Lamp(), Det(gonio), PLAN, RunSettings(settle_s=0.0))
    rec = SlowLogger()
    eng.subscribe(rec)
    go = threading.Event()

    def publisher() -> None:
        go.wait()
        while eng.state in ("idle", "running"):
            eng.publish_estimate(1, 90.0, [0.0, 1.0], [0.0, 0.0])

    threads = [threading.Thread(target=publisher) for _ in range(3)]
    for t in threads:
        t.start()
    eng.start()
    go.set()
    eng.wait(60)
    for t in threads:
        t.join(10)
    seqs = [d.seq for d in rec.docs]
    assert len(seqs) == len(set(seqs)), "duplicate sequence numbers"
    assert seqs == sorted(seqs), "documents delivered out of sequence order"
    assert sum(isinstance(d, PointDoc) for d in rec.docs) == len(PLAN)
    assert isinstance(rec.docs[-1], StopDoc)


class ClosedAfterStop:
    """A critical subscriber like the session writer: closed by the stop document."""

    def __init__(self) -> None:
        self.closed = False
        self.after_stop = 0

    def __call__(self, doc) -> None:
        if self.closed:
            self.after_stop += 1
            raise ValueError("the session file is closed")
        if isinstance(doc, StopDoc):
            self.closed = True


def test_estimate_after_the_stop_never_reaches_the_closed_writer():
    gonio = Gonio()
    eng = RunEngine(gonio, Lamp(), Det(gonio), paper_plan(30.0), RunSettings(settle_s=0.0))
    writer = ClosedAfterStop()
    eng.subscribe(writer, critical=True)
    stop = eng.run(timeout=30)
    assert stop.exit_status == "success"
    assert eng.publish_estimate(10, 90.0, [0.0, 1.0], [0.0, 0.0]) is False
    assert writer.after_stop == 0
    assert eng.stop_doc.exit_status == "success" and eng.subscriber_errors == []


class TwoAxisGonio(Gonio):
    """A goniometer without a tilt axis (the plane is fixed by the mount)."""

    axes = ("light", "detector")

    def move(self, targets, timeout_s=None):
        assert "tilt" not in targets
        measured = super().move(targets, timeout_s)
        return {k: v for k, v in measured.items() if k != "tilt"}


def test_no_tilt_axis_stores_no_invented_tilt_measurement():
    gonio = TwoAxisGonio()
    eng = RunEngine(gonio, Lamp(), Det(gonio), paper_plan(30.0), RunSettings(settle_s=0.0))
    docs = []
    eng.subscribe(docs.append)
    assert eng.run(timeout=30).exit_status == "success"
    pts = [d for d in docs if isinstance(d, PointDoc)]
    assert pts and all(math.isnan(p.measured["tilt"]) for p in pts)
    assert all(p.commanded["tilt"] == 90.0 for p in pts)
    assert all(math.isfinite(p.measured["light"]) for p in pts)


class LampNotReadyMidRun(Lamp):
    """Ready after warm-up, then on but no longer ready (unstable) from the 3rd status on."""

    def status(self) -> LampStatus:
        st = super().status()
        return LampStatus(on=st.on, ready=st.ready and self.n_status < 3, output=0.98)


def test_lamp_not_ready_during_run_is_a_safe_stop():
    gonio = Gonio()
    lamp = LampNotReadyMidRun()
    eng = RunEngine(gonio, lamp, Det(gonio), paper_plan(30.0), RunSettings(settle_s=0.0))
    stop = eng.run(timeout=30)
    assert stop.exit_status == "failed"
    assert "not ready" in stop.reason and stop.points == 2
    assert lamp.is_on is False


@pytest.mark.parametrize(
    ("st", "problem"),
    [
        (LampStatus(on=True, ready=True, output=1.0), ""),
        (LampStatus(on=True, ready=False, output=1.0), "lamp is not ready"),
        (LampStatus(on=False, ready=False, output=0.0), "lamp is off"),
        (LampStatus(on=True, ready=True, output=1.0, interlock_open=True), "interlock"),
        (LampStatus(on=True, ready=True, output=1.0, fault=True), "fault"),
    ],
)
def test_one_lamp_judgement(st, problem):
    got = lamp_problem(st)
    assert (problem in got) if problem else got == ""
    if problem:
        with pytest.raises(DeviceError, match=problem):
            check_lamp(st, "at point #3")
    else:
        check_lamp(st, "at point #3")


def test_calibration_checks_not_ready_too():
    from calibration import procedures

    st = LampStatus(on=True, ready=False, output=0.5)
    with pytest.raises(DeviceError, match="not ready"):
        procedures._check_lamp(st, "after warm-up")
