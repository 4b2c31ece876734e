"""Plans are generators of messages and one engine runs them all (issue 24).

A toy plan written only here runs on the engine unchanged (the engine knows no plan), and
Abort and EMERGENCY STOP given while the plan is in each kind of message — the lamp's warm-up,
a move, a settle wait, a point, a procedure step, a pause, the plan's own computation between
two messages — end it the same way: the lamp off within 1 s of the press (read back from the
emulated controller), the motion halted, no point after the press, exit status ``aborted``.
The simulated instrument is the real one (emulators behind real ports, the real drivers),
built by :func:`app.run.factory.build_instrument`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from app.documents import DecisionDoc, EstimateDoc, LogDoc, PointDoc, StartDoc, StopDoc
from app.engine import RunEngine
from app.plans.messages import (
    Axes,
    Call,
    Checkpoint,
    Close,
    Decide,
    Elapsed,
    Estimate,
    LampUp,
    Log,
    Measure,
    Move,
    Open,
    Positions,
    Route,
    Settle,
)
from app.plans.model import PlanPoint
from app.run.factory import build_instrument

ROOT = Path(__file__).resolve().parents[2]


def _instrument(tmp_path: Path, *, speed: str = "fast", warmup_tau_s: float | None = None):
    config = None
    if warmup_tau_s is not None:  # a slow lamp: a copy of the simulated config
        text = (ROOT / "config" / "simulated.toml").read_text()
        text = text.replace("lamp_warmup_tau_s = 0.2", f"lamp_warmup_tau_s = {warmup_tau_s}")
        assert f"lamp_warmup_tau_s = {warmup_tau_s}" in text
        config = tmp_path / "slow-lamp.toml"
        config.write_text(text)
    return build_instrument(
        config, "simulated", speed=speed, acceptance_deg=10.0, connect=True
    )  # fmt: skip


class Docs:
    def __init__(self) -> None:
        self.docs: list = []
        self.lock = threading.Lock()

    def __call__(self, doc) -> None:
        with self.lock:
            self.docs.append(doc)

    def of(self, kind) -> list:
        with self.lock:
            return [d for d in self.docs if isinstance(d, kind)]

    def said(self, text: str) -> bool:
        return any(text in d.message for d in self.of(LogDoc))


def toy_plan(seen: list):
    """A plan the engine has never heard of: every kind of message once."""
    axes = yield Axes()
    start = yield Positions()
    yield Open("toy", planned=2, to_do=2)
    p1 = PlanPoint(0, 90.0, 60.0, 120.0)
    p2 = PlanPoint(1, 90.0, 50.0, 130.0)
    yield Route([p1, p2])
    st = yield LampUp(1.0, 30.0)
    yield Log(f"toy: lamp output {st.output:.2f}")
    measured = yield Move({"light": 40.0, "detector": 140.0})
    yield Settle(0.01)
    doc = yield Measure(p1)
    seen.append(doc)
    reading = yield Call(lambda devices: devices.detector.read(1))
    yield Checkpoint()
    doc2 = yield Measure(p2)
    seen.append(doc2)
    yield Estimate(2, 90.0, (0.0, 1.0), (0.0, 0.0))
    yield Decide(1, ("a row",), stop_reason="toy done")
    wall = yield Elapsed()
    yield Close(park=False)
    return {"axes": axes, "start": start, "moved": measured, "reading": reading, "wall": wall}


def test_a_toy_plan_runs_on_the_engine_unchanged(tmp_path):
    with _instrument(tmp_path) as inst:
        seen: list = []
        eng = RunEngine(
            inst.gonio, inst.lamp, inst.detector, toy_plan(seen), inst.run_settings(),
            owner=inst.owner, what="the toy plan",
        )  # fmt: skip
        docs = Docs()
        eng.subscribe(docs)
        stop = eng.run(timeout=60)
        assert stop is not None and stop.exit_status == "success", stop
        assert eng.state == "done" and eng.describe() == "the toy plan"
        kinds = [d.kind for d in docs.docs if d.kind != "log"]
        assert kinds == ["start", "point", "point", "estimate", "decision", "stop"]
        start = docs.of(StartDoc)[0]
        assert (start.plan_name, start.planned, start.to_do) == ("toy", 2, 2)
        pts = docs.of(PointDoc)
        assert [p.plan_index for p in pts] == [0, 1] and stop.points == 2
        assert seen == pts  # what Measure returns is the point document published
        assert pts[0].measured["light"] == pytest.approx(60.0, abs=0.2)
        assert docs.of(EstimateDoc)[0].x == (0.0, 1.0)
        assert docs.of(DecisionDoc)[0].stop_reason == "toy done"
        res = eng.result
        assert set(res["axes"]) >= {"light", "detector"}
        assert res["start"] is not None and res["moved"]["light"] == pytest.approx(40.0, abs=0.2)
        assert res["reading"].n == 1 and res["wall"] >= 0.0
        assert docs.said("toy: lamp output")
        assert inst.devices.lamp.is_on is False and inst.lamp.status().on is False
        prog = eng.progress()
        assert (prog.done, prog.total) == (2, 2)


def test_a_plan_that_yields_no_message_fails_safely(tmp_path):
    def bad():
        yield Open("bad")
        yield LampUp(1.0, 30.0)
        yield "move please"

    with _instrument(tmp_path) as inst:
        eng = RunEngine(inst.gonio, inst.lamp, inst.detector, bad(), inst.run_settings())
        stop = eng.run(timeout=30)
        assert stop.exit_status == "failed" and "not a message" in stop.reason
        assert inst.devices.lamp.is_on is False


def test_a_plans_finally_runs_when_it_is_aborted(tmp_path):
    closed = threading.Event()

    def plan():
        try:
            yield Open("cleanup")
            while True:
                yield Settle(0.05)
        finally:
            closed.set()

    with _instrument(tmp_path) as inst:
        eng = RunEngine(inst.gonio, inst.lamp, inst.detector, plan(), inst.run_settings())
        eng.start()
        time.sleep(0.2)
        eng.abort("operator pressed Abort")
        assert eng.wait(10) == "aborted"
        assert closed.is_set()


# ------------------------------------------------------------------ a stop in every message
PHASES = ("lamp_up", "move", "settle", "measure", "call", "paused", "computing")


def phase_plan(phase: str, inst, far: dict[str, float]):
    """Lamp on, then the phase's long message (announced by a log line just before it)."""
    yield Open(f"phase {phase}")
    if phase == "lamp_up":
        yield Log("phase: in")
        yield LampUp(1.0, 300.0)  # a 30 s warm-up: the stop comes during it
        return
    yield LampUp(1.0, 30.0)
    yield Log("phase: in")
    if phase == "move":
        yield Move(far)
    elif phase == "settle":
        yield Settle(60.0)
    elif phase == "measure":
        yield Measure(PlanPoint(7, 90.0, far["light"], far["detector"]))
    elif phase == "call":

        def long_step(devices):  # a procedure that reads for a long time
            t_end = time.monotonic() + 60.0
            while time.monotonic() < t_end:
                devices.detector.read(1)
                devices.sleep(0.01)

        yield Call(long_step)
    elif phase == "paused":
        while True:
            yield Checkpoint()
            yield Settle(0.01)
    elif phase == "computing":  # the plan thinks (an estimator) between two messages
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            sum(range(10_000))
        yield Measure(PlanPoint(8, 90.0, 60.0, 120.0))
    yield Close()


def _moving(inst) -> bool:
    bus = inst.devices.bus
    return any(bus.servo(ax).read(122, 1)[0] != 0 for ax in ("light", "detector"))


@pytest.mark.parametrize("stop_kind", ["abort", "emergency_stop"])
@pytest.mark.parametrize("phase", PHASES)
def test_a_stop_in_every_kind_of_message_ends_the_plan_within_one_second(
    tmp_path, phase, stop_kind
):
    slow_lamp = 30.0 if phase == "lamp_up" else None
    with _instrument(tmp_path, speed="real", warmup_tau_s=slow_lamp) as inst:
        pos = inst.gonio.positions()
        # a long move, each arm on the side it is on now (no crossing)
        if pos["light"] < pos["detector"]:
            far = {"light": 100.0, "detector": 170.0}
        else:
            far = {"light": 170.0, "detector": 100.0}
        eng = RunEngine(
            inst.gonio, inst.lamp, inst.detector, phase_plan(phase, inst, far),
            inst.run_settings(), owner=inst.owner,
        )  # fmt: skip
        docs = Docs()
        eng.subscribe(docs)
        eng.start()
        deadline = time.monotonic() + 30
        while not docs.said("phase: in") and time.monotonic() < deadline:
            time.sleep(0.005)
        assert docs.said("phase: in"), [d.message for d in docs.of(LogDoc)]
        if phase == "paused":
            eng.pause()
            while eng.state != "paused" and time.monotonic() < deadline:
                time.sleep(0.005)
            assert eng.state == "paused"
        time.sleep(0.4)  # well inside the message
        assert inst.devices.lamp.is_on
        if phase in ("move", "measure"):
            assert _moving(inst), "the move should still be on its way"
        n_points = len(docs.of(PointDoc))
        t0 = time.monotonic()
        getattr(eng, stop_kind)("operator pressed the button")
        while inst.devices.lamp.is_on and time.monotonic() - t0 < 5:
            time.sleep(0.002)
        lamp_off_s = time.monotonic() - t0
        assert lamp_off_s < 1.0, f"lamp off {lamp_off_s:.2f} s after the {stop_kind}"
        if stop_kind == "emergency_stop":  # halted where it is, within the second
            while _moving(inst) and time.monotonic() - t0 < 5:
                time.sleep(0.005)
            halted_s = time.monotonic() - t0
            assert halted_s < 1.0, f"still moving {halted_s:.2f} s after the emergency stop"
        assert eng.wait(20) == "aborted", eng.stop_doc
        stop = docs.of(StopDoc)[0]
        assert stop.exit_status == "aborted" and stop.reason == "operator pressed the button"
        assert len(docs.of(PointDoc)) == n_points  # no point after the press
        assert inst.devices.lamp.is_on is False and inst.lamp.status().on is False
        if phase in ("move", "measure"):  # the move was cut short: the far target not reached
            now = inst.gonio.positions()
            assert abs(now["light"] - far["light"]) > 1.0
        if stop_kind == "emergency_stop":
            assert not docs.said("arms parked")


def test_the_engine_knows_no_plan():
    """app/engine.py names no plan: no planner, no adaptive branch, no raster loop (outside
    its docstrings); the raster is reached only as the default plan of a Plan given as data."""
    import ast

    src = (ROOT / "app" / "engine.py").read_text()
    tree = ast.parse(src)
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc is not None:
                docstrings.add(doc)
    words: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            words.append(node.id)
        elif isinstance(node, ast.Attribute):
            words.append(node.attr)
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            words.append(node.name)
        elif isinstance(node, ast.arg):
            words.append(node.arg)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value not in docstrings:
                words.append(node.value)
    text = " ".join(words).lower()
    for word in ("planner", "adaptive", "_run_route", "calibration", "procedure"):
        assert word not in text, word


def test_a_runs_preparation_is_one_plan_on_one_engine(tmp_path):
    """The automatic dark and reference before a run are one calibration plan run by one
    engine (the devices never change hands between the two steps), then the run's engine."""
    from app.plans import resolve_plan
    from app.run.service import RunRequest, prepare_run
    from calibration.records import CalibrationStore

    with _instrument(tmp_path) as inst:
        seen: list = []
        done = threading.Event()

        def watch() -> None:
            while not done.is_set():
                eng = inst.owner.engine
                if eng is not None and (not seen or seen[-1] is not eng):
                    seen.append(eng)
                time.sleep(0.0005)

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        request = RunRequest(
            resolve_plan("paper@10"), tmp_path / "s.h5", calibration="measure", estimate_every=0
        )
        run = prepare_run(inst, request, store=CalibrationStore(tmp_path / "cal"))
        done.set()
        t.join(5)
        run.close()
        assert len(seen) == 1, [e.describe() for e in seen]
        assert seen[0].describe() == "calibration reference"  # the step it ended with
        assert seen[0].stop_doc.exit_status == "success"
        assert set(run.records) == {"dark", "reference"} and run.records["reference"] is not None


def _wait(cond, timeout: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.002)
    return cond()


def test_pause_resume_and_abort_of_an_adaptive_run(tmp_path):
    """The adaptive plan on the one engine (the run service's pipeline, the session written):
    a pause holds between two points, resume goes on, Abort ends it with the lamp off; the
    planner has seen exactly the points the session stored."""
    from app.plans.model import AdaptiveSettings, adaptive_plan
    from app.run.service import RunRequest, prepare_run
    from app.session import read_session
    from calibration.records import CalibrationStore

    plan = adaptive_plan(2.0, settings=AdaptiveSettings(max_points=80))
    out = tmp_path / "a.h5"
    with _instrument(tmp_path) as inst:
        run = prepare_run(
            inst, RunRequest(plan, out, calibration="measure", estimate_every=0),
            store=CalibrationStore(tmp_path / "cal"),
        )  # fmt: skip
        assert run.planner is not None
        docs = Docs()
        run.subscribe(docs)
        eng = run.engine
        run.start()
        assert _wait(lambda: len(docs.of(PointDoc)) >= 10)
        eng.pause()
        assert _wait(lambda: eng.state == "paused")
        n = len(docs.of(PointDoc))
        time.sleep(0.5)
        assert len(docs.of(PointDoc)) == n and inst.devices.lamp.is_on  # held, lamp on
        eng.resume()
        assert _wait(lambda: len(docs.of(PointDoc)) >= n + 5)
        t0 = time.monotonic()
        eng.abort("operator pressed Abort")
        assert _wait(lambda: inst.devices.lamp.is_on is False, 5.0)
        assert time.monotonic() - t0 < 1.0
        assert run.wait(20) == "aborted"
        run.close()
        assert len(docs.of(DecisionDoc)) >= 1
        s = read_session(out)
        assert s.exit_status == "aborted" and len(s.points) == len(docs.of(PointDoc))
        assert sorted(run.planner.values) == sorted(int(i) for i in s.points["plan_index"])


def test_pause_and_resume_of_a_calibration_sequence(tmp_path):
    """A pause given to the calibration sequence's hook holds its step at the next device
    command; resume finishes it (the records made as without the pause)."""
    from app.run.calibrations import MemoryStore, calibrate
    from app.run.procedure import StepHook

    with _instrument(tmp_path) as inst:
        hook = StepHook()
        result: dict = {}

        def work() -> None:
            result["cal"] = calibrate(
                inst, measure=("dark", "reference"), store=MemoryStore(), hook=hook
            )

        t = threading.Thread(target=work)
        t.start()
        assert _wait(lambda: hook.engine is not None and hook.engine.state == "running")
        eng = hook.engine
        hook.pause()
        assert _wait(lambda: eng.state == "paused")
        time.sleep(0.3)
        assert eng.state == "paused" and t.is_alive()
        hook.resume()
        t.join(60)
        assert not t.is_alive()
        cal = result["cal"]
        assert cal.measured == ["dark", "reference"] and eng.stop_doc.exit_status == "success"
        assert inst.devices.lamp.is_on is False
